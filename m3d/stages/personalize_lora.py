"""Personalizing Stable Diffusion (`m3d personalize --prior diffusers:PATH`): the part of the
personalize stage (m3d.stages.personalize) that trains LoRA adapters of the U-Net and the
identifier's embedding (m3d.priors.lora), in the stage's loop, with its losses."""

from collections.abc import Callable
from dataclasses import dataclass

import torch

from m3d.priors import lora
from m3d.priors.protocol import PromptEmbedding
from m3d.stages.config import PersonalizeConfig


@dataclass
class LoraRun:
    """The adapters and the identifier of one Stable Diffusion prior being personalized."""

    space: str
    prior: object
    base: dict
    token: str
    token_id: int
    vector: torch.nn.Parameter
    rank: int
    optimizer: torch.optim.Optimizer | None = None
    iteration: int = 0
    seconds: float = 0.0
    seed: int = 0

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        return {**lora.adapter_parameters(self.prior), "token.embedding": self.vector}

    def groups(self, cfg: PersonalizeConfig) -> list[dict]:
        adapters = list(lora.adapter_parameters(self.prior).values())
        return [
            {"params": adapters, "lr": cfg.lora_lr},
            {"params": [self.vector], "lr": cfg.token_lr},
        ]

    def begin(self) -> Callable[[], None]:
        """Adapters trainable; the identifier's embedding taken from `vector` (with gradients)
        by a hook on the token embedding."""
        for p in lora.adapter_parameters(self.prior).values():
            p.requires_grad_(True)
        self.vector.requires_grad_(True)
        self.prior.denoiser.train()
        embedding = self.prior.text_encoder.get_input_embeddings()

        def replace(module, inputs, output):
            chosen = (inputs[0] == self.token_id)[..., None]
            return torch.where(chosen, self.vector.to(output), output)

        hook = embedding.register_forward_hook(replace)

        def end() -> None:
            hook.remove()
            for p in self.parameters().values():
                p.requires_grad_(False)
            self.prior.denoiser.eval()
            with torch.no_grad():
                embedding.weight[self.token_id] = self.vector.to(embedding.weight)
            self.prior.forget_prompts()

        return end

    def scored(self):
        return _WithGradients(self.prior)

    def record(self) -> dict:
        return {
            "kind": "lora",
            "base": self.base,
            "token": self.token,
            "rank": self.rank,
            "targets": list(lora.TARGETS),
            "iterations": self.iteration,
            "seconds": self.seconds,
        }

    def tensors(self) -> dict[str, torch.Tensor]:
        vector = self.vector.detach().float().cpu().reshape(1, -1).contiguous()
        return {**lora.adapter_tensors(self.prior), "token.embedding": vector}

    def to(self, device: str) -> "LoraRun":
        return self  # the pipeline was loaded on its device


class _WithGradients:
    """A Stable Diffusion prior whose prompts are encoded afresh, with gradients (its own
    encode_prompts caches them without); the rest of the protocol is the prior's."""

    def __init__(self, prior) -> None:
        self.prior = prior
        self.space, self.image_size, self.schedule = prior.space, prior.image_size, prior.schedule
        self.guidance_scale = prior.guidance_scale
        self.coarse_guidance_scale = prior.coarse_guidance_scale
        self.sample_guidance_scale = prior.sample_guidance_scale
        self.camera_aware, self.image_conditioned = prior.camera_aware, prior.image_conditioned
        self.encode_references = prior.encode_references
        self.latent_shape, self.decode_latents = prior.latent_shape, prior.decode_latents
        self.encode_images, self.predict_noise = prior.encode_images, prior.predict_noise
        self.modules = prior.modules

    def encode_prompts(self, prompts, negative) -> PromptEmbedding:
        prior = self.prior
        tokens = prior.tokenizer(
            list(prompts) + list(negative),
            padding="max_length",
            max_length=prior.tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        )
        device = next(prior.text_encoder.parameters()).device
        hidden = prior.text_encoder(tokens.input_ids.to(device))[0].to(prior.device, prior.dtype)
        return PromptEmbedding(cond=hidden[: len(prompts)], uncond=hidden[len(prompts) :])


class LoraParts:
    """How a Stable Diffusion prior is personalized: adapters and an identifier added to it, in
    place (its class images are sampled first)."""

    def __init__(self, rank: int) -> None:
        self.rank = rank

    def new(self, space: str, base, ref: dict, token: str, seed: int) -> LoraRun:
        token_id = lora.add_identifier(base, token)
        with torch.random.fork_rng(devices=[]):  # peft draws the adapters' initial weights
            torch.manual_seed(seed)
            lora.add_adapters(base, self.rank)
        _adapters_in_float32(base)
        row = base.text_encoder.get_input_embeddings().weight[token_id].detach().float().clone()
        vector = torch.nn.Parameter(row)
        return LoraRun(space, base, ref, token, token_id, vector, self.rank, seed=seed)

    def saved(self, checkpoint, record: dict, space, base, ref, source: str, seed: int):
        from peft.utils import set_peft_model_state_dict

        run = LoraParts(int(record["rank"])).new(space, base, ref, record["token"], seed)
        state = {k[5:]: v for k, v in checkpoint.tensors.items() if k.startswith("lora.")}
        set_peft_model_state_dict(base.denoiser.unet, state)
        _adapters_in_float32(base)
        with torch.no_grad():
            run.vector.copy_(checkpoint.tensors["token.embedding"].reshape(-1))
        run.iteration, run.seconds = record["iterations"], record["seconds"]
        return run


def _adapters_in_float32(prior) -> None:
    """Adam's small steps are lost in half precision: the adapters train in float32."""
    for p in lora.adapter_parameters(prior).values():
        p.data = p.data.float()

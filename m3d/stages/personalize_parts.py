"""The parts of a personalize run: how each builtin prior is fine-tuned (a copy with the
identifier added as a new row of its vocabulary; its denoiser and that row are trained). The
LoRA parts of Stable Diffusion are m3d.stages.personalize_lora's; both give the stage the same
methods (m3d.stages.personalize)."""

from collections.abc import Callable
from dataclasses import dataclass

import torch

from m3d.formats.configs import config_to_dict
from m3d.priors.personal import builtin_part, part_tensors, with_identifier
from m3d.stages.config import PersonalizeConfig


def learning_rate(cfg: PersonalizeConfig, space: str) -> float:
    """The rate of the part of `space`'s denoiser."""
    return cfg.pixel_lr if space == "pixel" else cfg.latent_lr


@dataclass
class PartRun:
    """One builtin prior's fine-tuning: what the loop needs (iteration, seconds, seed) and
    keeps. The denoiser and the identifier's row of the token embedding are trained."""

    space: str
    prior: object
    base: dict
    """What identifies the base prior (a builtin one: its id and weights' sha256)."""
    optimizer: torch.optim.Optimizer | None
    iteration: int = 0
    seconds: float = 0.0
    seed: int = 0

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        """The trained parameters by checkpoint name."""
        named = {f"{self.space}.denoiser.{k}": p for k, p in self.prior.denoiser.named_parameters()}
        named[f"{self.space}.text_encoder.tokens.weight"] = self.prior.text_encoder.tokens.weight
        return named

    def groups(self, cfg: PersonalizeConfig) -> list[dict]:
        """The optimizer's parameter groups, each at its rate."""
        embedding = self.prior.text_encoder.tokens.weight
        return [
            {
                "params": list(self.prior.denoiser.parameters()),
                "lr": learning_rate(cfg, self.space),
            },
            {"params": [embedding], "lr": cfg.token_lr},
        ]

    def begin(self) -> Callable[[], None]:
        """Make the trained parameters trainable; the function that puts them back."""
        denoiser, embedding = self.prior.denoiser, self.prior.text_encoder.tokens.weight
        denoiser.train().requires_grad_(True)
        embedding.requires_grad_(True)
        rows = torch.zeros(embedding.shape[0], 1, device=embedding.device)
        rows[-1] = 1  # the identifier's row: every other word keeps its meaning
        hook = embedding.register_hook(lambda grad: grad * rows.to(grad))

        def end() -> None:
            hook.remove()
            denoiser.eval().requires_grad_(False)
            embedding.requires_grad_(False)

        return end

    def scored(self):
        """The prior as the training loss calls it (prompts encoded with gradients)."""
        return self.prior

    def record(self) -> dict:
        """What the file's `parts` keeps of this part."""
        return {
            "kind": "builtin",
            "prior": config_to_dict(self.prior.config),
            "base": self.base,
            "iterations": self.iteration,
            "seconds": self.seconds,
        }

    def tensors(self) -> dict[str, torch.Tensor]:
        return part_tensors(self.space, self.prior)

    def to(self, device: str) -> "PartRun":
        self.prior.to(device)
        return self


class BuiltinParts:
    """How the builtin priors are personalized: each one a copy with the identifier added."""

    def new(self, space: str, base, ref: dict, token: str, seed: int) -> PartRun:
        return PartRun(space, with_identifier(base, token), ref, None, seed=seed)

    def saved(self, checkpoint, record: dict, space, base, ref, source: str, seed: int):
        prior = builtin_part(checkpoint, record, space, source)
        return PartRun(space, prior, ref, None, record["iterations"], record["seconds"], seed)


BUILTIN = BuiltinParts()

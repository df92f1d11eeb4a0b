"""Real text-to-image models as priors: `--prior diffusers:PATH_OR_ID[#OPTIONS]`.

PATH is a diffusers pipeline folder (`model_index.json` with its component folders); an ID such
as `stabilityai/stable-diffusion-2-1-base` is looked up in the offline Hugging Face cache
(nothing is downloaded unless `M3D_ALLOW_DOWNLOAD=1` or `--allow-download`). The pipeline's
class decides the prior's space:

- `StableDiffusionPipeline` (Stable Diffusion 1.x and 2.x): a latent prior. Images go through the
  VAE encoder with gradients (its latent mean, times the VAE's scaling factor); the paper's
  refine stage. v-prediction models (SD 2.x 768-v) are turned into noise predictions.
- `IFPipeline` (DeepFloyd IF stage I): a pixel prior at 64²; its U-Net's learned-variance
  channels are dropped. The paper's coarse stage used eDiff-I's base model, which is not open.

The folder is checked before anything is loaded (m3d.priors.diffusers_folder): no pickle file
anywhere in it, each component of a class known for it, weights in readable safetensors only.

fp16 on CUDA, fp32 on CPU. OPTIONS, comma-separated: `attention-slicing`, `vae-slicing` (on by
default on CUDA), `cpu-offload`, which keeps the text encoder on the CPU (prompts are encoded
once and cached, so it is used only for new prompts), and `ip-adapter=DIR`, an IP-Adapter that
makes a Stable Diffusion prior read reference images (m3d.priors.ip_adapter; --style,
--reference). Prompt embeddings are cached in memory and
on disk (`$M3D_CACHE`, else `$XDG_CACHE_HOME/m3d`, else ~/.cache/m3d, in `prompts/`), keyed by the
model's text encoder and the prompt, as safetensors files.
"""

import hashlib
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from safetensors import SafetensorError
from torch import Tensor, nn

from m3d.cache import cache_folder
from m3d.errors import InputError
from m3d.formats.cached import read_cached, write_cached
from m3d.priors.diffusers_folder import WEIGHTS, pipeline_space, resolve_folder
from m3d.priors.ip_adapter import adapter_files, load_ip_adapter
from m3d.priors.protocol import PromptEmbedding
from m3d.priors.schedule import NoiseSchedule

OPTIONS = ("attention-slicing", "vae-slicing", "cpu-offload", "ip-adapter=DIR")
GUIDANCE = {"latent": 100.0, "pixel": 20.0}  # threestudio's known-good Magic3D settings


def parse_options(value: str) -> tuple[str, list[str], str | None]:
    """The target of `diffusers:value` (PATH_OR_ID[#OPTIONS]), its flags and its IP-Adapter
    (None: none); an unknown option is an InputError."""
    target, _, options = value.partition("#")
    chosen, adapter = [], None
    for option in (o for o in options.split(",") if o):
        name, equals, argument = option.partition("=")
        if name == "ip-adapter" and equals and argument:
            adapter = argument
        elif option in OPTIONS[:3]:
            chosen.append(option)
        else:
            raise InputError(
                f"--prior diffusers:{value}: unknown option {option!r}; use {', '.join(OPTIONS)}"
            )
    if adapter is not None and "attention-slicing" in chosen:  # sliced attention drops it
        raise InputError(
            f"--prior diffusers:{value}: attention-slicing replaces an IP-Adapter's attention; "
            "leave one of them out"
        )
    return target, chosen, adapter


def load_diffusers_prior(value: str, device: str = "cpu", allow_download: bool = False):
    """The prior `diffusers:value` names (value: PATH_OR_ID[#OPTIONS])."""
    target, chosen, adapter = parse_options(value)
    files = adapter_files(adapter) if adapter is not None else None
    allow_download = allow_download or os.environ.get("M3D_ALLOW_DOWNLOAD") == "1"
    folder = resolve_folder(target, allow_download)
    space, index = pipeline_space(folder, target)
    if files is not None and space != "latent":
        raise InputError(
            f"--prior diffusers:{value}: an IP-Adapter is for a Stable Diffusion pipeline, not "
            "DeepFloyd IF"
        )
    return DiffusersPrior(folder, space, index, torch.device(device), chosen, files)


class DiffusersPrior:
    """A diffusers pipeline's components behind the Prior protocol."""

    camera_aware = False  # the pipelines know a view by its prompt's view words only

    def __init__(
        self, folder: Path, space: str, index: dict, device, options, adapter=None
    ) -> None:
        import diffusers
        import transformers

        self.space, self.folder, self.device = space, folder, device
        self.dtype = torch.float16 if device.type == "cuda" else torch.float32
        self.guidance_scale = self.coarse_guidance_scale = GUIDANCE[space]
        if space == "pixel":  # beside a latent prior too (a PixelPrior)
            self.beside_guidance_scale = GUIDANCE[space]
        self.sample_guidance_scale = 7.5  # the diffusers pipelines' own default

        def component(name: str, library):
            """A component, of a class and with weights that pipeline_space checked."""
            cls = getattr(library, index[name][1], None)
            if cls is None:
                raise InputError(
                    f"{folder / name}: unknown {library.__name__} class {index[name][1]}"
                )
            safe = {"use_safetensors": True} if name in WEIGHTS else {}
            try:
                return cls.from_pretrained(folder / name, local_files_only=True, **safe)
            except (OSError, ValueError, SafetensorError) as error:
                raise InputError(f"{folder / name}: cannot load ({error})") from None

        self.tokenizer = component("tokenizer", transformers)
        self.text_encoder = component("text_encoder", transformers).eval().requires_grad_(False)
        _check_prompt_length(self.tokenizer, self.text_encoder, folder)
        self.denoiser = DiffusersUNet(component("unet", diffusers).eval().requires_grad_(False))
        scheduler = component("scheduler", diffusers)
        self.prediction = scheduler.config.get("prediction_type", "epsilon")
        self.schedule = NoiseSchedule(scheduler.alphas_cumprod.float())
        self.vae = None
        unet = self.denoiser.unet
        side = unet.config.sample_size
        if space == "latent":
            self.vae = component("vae", diffusers).eval().requires_grad_(False)
            factor = 2 ** (len(self.vae.config.block_out_channels) - 1)
            self.latent_shape = (unet.config.in_channels, side, side)
            self.image_size = side * factor
            self.scaling = float(self.vae.config.get("scaling_factor", 0.18215))
            if "vae-slicing" in options or device.type == "cuda":
                self.vae.enable_slicing()
        else:
            self.image_size = side
        self.adapter = None  # IP-Adapter (m3d.priors.ip_adapter): reference images
        if adapter is not None:
            self.adapter = load_ip_adapter(adapter, unet)
        if "attention-slicing" in options:
            unet.set_attention_slice("auto")
        self.offload = "cpu-offload" in options
        self._memory: dict[str, Tensor] = {}
        self._cache_key = _model_key(folder)
        self.to(device)

    # --- the Prior protocol ---------------------------------------------------------------------

    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> PromptEmbedding:
        rows = [self._embedding(p) for p in list(prompts) + list(negative)]
        embedded = torch.stack(rows).to(self.device, self.dtype)
        return PromptEmbedding(cond=embedded[: len(prompts)], uncond=embedded[len(prompts) :])

    def encode_images(self, images: Tensor) -> Tensor:
        if self.vae is None:
            return images * 2 - 1
        x = (images * 2 - 1).to(self.dtype)
        return self.vae.encode(x).latent_dist.mean.float() * self.scaling

    def decode_latents(self, latents: Tensor) -> Tensor:
        decoded = self.vae.decode((latents / self.scaling).to(self.dtype)).sample.float()
        return ((decoded + 1) / 2).clamp(0, 1)

    @property
    def image_conditioned(self) -> bool:
        return self.adapter is not None

    def encode_references(self, images: Tensor) -> Tensor:
        """The IP-Adapter's tokens of reference images in [0, 1] (any size)."""
        if self.adapter is None:
            raise ValueError("encode_references: this pipeline has no image conditioning")
        return self.adapter.tokens(images.to(self.device))

    def predict_noise(
        self,
        noisy: Tensor,
        t: Tensor,
        embedding: Tensor,
        camera: Tensor | None = None,
        reference: Tensor | None = None,
    ) -> Tensor:
        if self.adapter is not None and reference is None:  # a row of zero tokens: none
            tokens = self.adapter.projection_shape
            reference = torch.zeros(len(noisy), *tokens, device=noisy.device, dtype=self.dtype)
        image = None if reference is None else reference.to(noisy.device, self.dtype)
        out = self.denoiser(noisy.to(self.dtype), t, embedding, image).float()
        if self.prediction == "v_prediction":
            abar = self.schedule.alphas_cumprod.to(noisy.device)[t].view(-1, 1, 1, 1)
            out = abar.sqrt() * out + (1 - abar).sqrt() * noisy
        return out

    def modules(self) -> Mapping[str, nn.Module]:
        named = {"denoiser": self.denoiser, "text_encoder": self.text_encoder}
        return named | ({"vae": self.vae} if self.vae is not None else {})

    def to(self, device) -> "DiffusersPrior":
        self.device = torch.device(device)
        for name, module in self.modules().items():
            keep_on_cpu = name == "text_encoder" and self.offload
            module.to("cpu" if keep_on_cpu else self.device, self.dtype)
        if self.adapter is not None:
            self.adapter.to(self.device, self.dtype)
        return self

    # --- prompt embeddings, cached in memory and on disk -----------------------------------------

    def forget_prompts(self) -> None:
        """Drop the embeddings kept in memory (after its text encoder changed: a new word, or
        a trained identifier)."""
        self._memory.clear()

    def _embedding(self, prompt: str) -> Tensor:
        if prompt in self._memory:
            return self._memory[prompt]
        key = hashlib.sha256((self._cache_key + prompt).encode()).hexdigest()
        file = cache_folder("prompts") / f"{key}.safetensors"
        kept = read_cached(file)
        if kept is not None and "embedding" in kept:
            embedding = kept["embedding"]
        else:
            embedding = self._encode(prompt).cpu()
            write_cached(file, {"embedding": embedding})
        self._memory[prompt] = embedding
        return embedding

    @torch.no_grad()
    def _encode(self, prompt: str) -> Tensor:
        tokens = self.tokenizer(
            prompt,
            padding="max_length",
            max_length=self.tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        )
        device = next(self.text_encoder.parameters()).device
        mask = tokens.get("attention_mask") if self.space == "pixel" else None  # T5 masks padding
        hidden = self.text_encoder(
            tokens.input_ids.to(device),
            attention_mask=None if mask is None else mask.to(device),
        )[0]
        return hidden[0].float()


class DiffusersUNet(nn.Module):
    """A diffusers U-Net behind the builtin denoisers' call: eps(x_t, t, text tokens), with IF's
    learned-variance channels dropped (also what `m3d prior export-onnx` exports); an
    IP-Adapter's U-Net also takes the image's tokens, through its added conditions."""

    def __init__(self, unet: nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, noisy: Tensor, t: Tensor, text: Tensor, image: Tensor | None = None):
        added = None if image is None else {"image_embeds": [image[:, None]]}
        out = self.unet(noisy, t, encoder_hidden_states=text, added_cond_kwargs=added).sample
        return out[:, : noisy.shape[1]]


MAX_PROMPT_TOKENS = 4096  # transformers' placeholder for "not set" is 10**30


def _check_prompt_length(tokenizer, text_encoder, folder: Path) -> None:
    """Prompts are padded to the tokenizer's model_max_length: it must be set, and within the
    positions the text encoder has (CLIP's max_position_embeddings)."""
    length = tokenizer.model_max_length
    positions = getattr(text_encoder.config, "max_position_embeddings", None)
    limit = positions or MAX_PROMPT_TOKENS
    if isinstance(length, int) and 1 <= length <= limit:
        return
    told = "sets no model_max_length" if length > MAX_PROMPT_TOKENS else f"has {length}"
    fits = f"the text encoder takes {positions} tokens" if positions else "77 is usual"
    raise InputError(
        f'{folder / "tokenizer"}: its tokenizer {told} ({fits}); set "model_max_length": '
        f"{positions or 77} in its tokenizer_config.json"
    )


def _model_key(folder: Path) -> str:
    """What identifies a text encoder: its config and the size and time of its weights."""
    encoder = folder / "text_encoder"
    parts = [(encoder / "config.json").read_text() if (encoder / "config.json").is_file() else ""]
    for file in sorted(encoder.glob("*.safetensors")):  # the only weights m3d loads
        stat = file.stat()
        parts.append(f"{file.name}:{stat.st_size}:{stat.st_mtime_ns}")
    return str(folder.resolve()) + "\n" + "\n".join(parts) + "\n"

"""The builtin priors: the world-vocabulary text encoder and a small U-Net, behind the protocol.

The pixel prior denoises 32² images mapped to [-1, 1] (the coarse stage's prior); the latent
prior denoises the latents of a small VAE (m3d.priors.builtin.vae) of 128² images, and score
distillation differentiates its encoder (the refine stage's prior, as Stable Diffusion is the
paper's). Weights come from the training recipes (the repository's `training` package,
`python -m training`, outside the installed package); a freshly built prior has random weights.
"""

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Annotated, Any, ClassVar

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from m3d.errors import CheckpointError
from m3d.formats.configs import Between, config_from_dict
from m3d.priors.builtin import vae
from m3d.priors.builtin.reference import ReferenceEncoder
from m3d.priors.builtin.text import TextEncoder, text_problems, tokenize
from m3d.priors.builtin.unet import UNet, UNetConfig, Width
from m3d.priors.builtin.vae import VAE, VAEConfig
from m3d.priors.protocol import PromptEmbedding
from m3d.priors.schedule import NoiseSchedule

log = logging.getLogger(__name__)


BRANCHES_ADDED = ({"camera": False}, {"reference": False}, {"reference_as_prompt": False})
"""The prior config keys recorded since later versions, and what a prior recorded before them
was (both configs')."""


@dataclass(frozen=True)
class BuiltinConfig:
    """Everything needed to rebuild a builtin prior before loading its weights (flat, so that
    it travels in a checkpoint's lineage like any stage config)."""

    image_size: Annotated[int, Between(8, 1024)] = 32
    """Image size the prior denoises (pixels)."""
    widths: tuple[Width, Width, Width] = (32, 64, 128)
    """Channels of the U-Net's three levels."""
    text_width: Annotated[int, Between(1, 4096)] = 64
    """Width of the text encoder and of the cross-attention keys."""
    text_layers: Annotated[int, Between(1, 64)] = 2
    """Transformer layers of the text encoder."""
    heads: Annotated[int, Between(1, 64)] = 4
    """Attention heads."""
    steps: Annotated[int, Between(2, 100_000)] = 1000
    """Diffusion timesteps of the (linear) noise schedule."""
    tokens: tuple[str, ...] = ()
    """Identifiers added to the vocabulary by `m3d personalize` (rows after the world's)."""
    camera: bool = False
    """Camera-aware: the denoiser also reads each view's camera (elevation, azimuth, distance,
    focal), as multi-view priors do, so that a view's side of the object is its own."""
    reference: bool = False
    """Image-conditioned: the denoiser also reads a reference image's tokens (a style or
    content image: m3d.priors.builtin.reference) beside the prompt's."""
    reference_as_prompt: bool = True
    """How the reference's tokens are read: beside the prompt's, in its attention (since this
    key; before it, in attention layers of their own, a layout that no longer builds: such a
    file loads without its image conditioning, `without_old_reference`)."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = BRANCHES_ADDED

    def unet(self) -> UNetConfig:
        return UNetConfig(
            channels=3,
            widths=self.widths,
            text_width=self.text_width,
            heads=self.heads,
            camera=self.camera,
            reference=self.reference,
        )

    def problems(self) -> list[str]:
        """What in this config the prior cannot be built or run with (empty when nothing)."""
        found = text_problems(self.text_width, self.heads, self.tokens) + self.unet().problems()
        if self.image_size % 4:  # the U-Net halves the image twice and doubles it back
            found.append(f"image_size {self.image_size} is not a multiple of 4")
        return found


class BuiltinPrior:
    """What both builtin priors share: the world-vocabulary text encoder and a U-Net denoiser.
    Their SDS guidance values were chosen on the builtin world (docs/builtin-priors.md,
    "Using the priors in score distillation")."""

    space: str
    guidance_scale: float
    coarse_guidance_scale: float
    sample_guidance_scale: float

    def __init__(self, config) -> None:
        self.config = config
        self.image_size = config.image_size
        self.schedule = NoiseSchedule.linear(config.steps)
        self.text_encoder = TextEncoder(
            config.text_width, config.text_layers, config.heads, config.tokens
        )
        self.denoiser = UNet(config.unet())
        self.reference_encoder = ReferenceEncoder(config.text_width) if config.reference else None

    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> PromptEmbedding:
        ids = tokenize(list(prompts) + list(negative), self.config.tokens)
        embedded = self.text_encoder(ids.to(self.text_encoder.tokens.weight.device))
        return PromptEmbedding(cond=embedded[: len(prompts)], uncond=embedded[len(prompts) :])

    def encode_images(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B 3 H W"]:
        return images * 2 - 1

    @property
    def camera_aware(self) -> bool:
        return self.config.camera

    @property
    def image_conditioned(self) -> bool:
        return self.config.reference

    def encode_references(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B T D"]:
        """Tokens of reference images in [0, 1] (any size), which `predict_noise` attends to."""
        if self.reference_encoder is None:
            raise ValueError("encode_references: this prior has no image conditioning")
        return self.reference_encoder(images * 2 - 1)

    def predict_noise(
        self,
        noisy: Float[Tensor, "B C h w"],
        t: Int[Tensor, " B"],
        embedding: Tensor,
        camera: Float[Tensor, "B 4"] | None = None,
        reference: Float[Tensor, "B T D"] | None = None,
    ) -> Float[Tensor, "B C h w"]:
        if reference is None:
            return self.denoiser(noisy, t, embedding, camera)
        return self.denoiser(noisy, t, embedding, camera, reference)

    def modules(self) -> Mapping[str, nn.Module]:
        named = {"denoiser": self.denoiser, "text_encoder": self.text_encoder}
        if self.reference_encoder is not None:
            named["reference_encoder"] = self.reference_encoder
        return named

    def to(self, device: torch.device | str) -> "BuiltinPrior":
        for module in self.modules().values():
            module.to(device)
        return self


class BuiltinPixelPrior(BuiltinPrior):
    """A pixel-space prior over the builtin world's captions."""

    space = "pixel"
    guidance_scale = 2.0
    coarse_guidance_scale = 2.0
    beside_guidance_scale = 3.0
    """Its guidance where it scores beside a latent prior (refine and edit)."""
    sample_guidance_scale = 3.0

    def __init__(self, config: BuiltinConfig = BuiltinConfig()) -> None:
        super().__init__(config)


@dataclass(frozen=True)
class LatentConfig:
    """A builtin latent prior: its VAE, and a denoiser of the VAE's latents (flat, like
    BuiltinConfig)."""

    image_size: Annotated[int, Between(8, 1024)] = 128
    """Image size the prior scores (pixels); latents are a quarter of it."""
    widths: tuple[Width, Width, Width] = (32, 64, 128)
    """Channels of the U-Net's three levels."""
    text_width: Annotated[int, Between(1, 4096)] = 64
    """Width of the text encoder and of the cross-attention keys."""
    text_layers: Annotated[int, Between(1, 64)] = 2
    """Transformer layers of the text encoder."""
    heads: Annotated[int, Between(1, 64)] = 4
    """Attention heads."""
    steps: Annotated[int, Between(2, 100_000)] = 1000
    """Diffusion timesteps of the (linear) noise schedule."""
    vae_width: Annotated[int, Between(1, 2048)] = VAEConfig.width
    """Channels of the VAE's convolutions."""
    vae_blocks: Annotated[int, Between(0, 64)] = VAEConfig.blocks
    """Residual blocks of the VAE's encoder and decoder."""
    latent_channels: Annotated[int, Between(1, 256)] = VAEConfig.latent_channels
    """Channels of the latent image."""
    latent_mean: tuple[float, ...] = ()
    """Per-channel mean of the VAE's latents on training renders (empty: not yet measured)."""
    latent_std: tuple[float, ...] = ()
    """Per-channel standard deviation of the VAE's latents on training renders."""
    tokens: tuple[str, ...] = ()
    """Identifiers added to the vocabulary by `m3d personalize` (rows after the world's)."""
    camera: bool = False
    """As BuiltinConfig.camera."""
    reference: bool = False
    """As BuiltinConfig.reference."""
    reference_as_prompt: bool = True
    """As BuiltinConfig.reference_as_prompt."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = BRANCHES_ADDED

    def vae(self) -> VAEConfig:
        return VAEConfig(self.vae_width, self.vae_blocks, self.latent_channels)

    def unet(self) -> UNetConfig:
        return UNetConfig(
            channels=self.latent_channels,
            widths=self.widths,
            text_width=self.text_width,
            heads=self.heads,
            camera=self.camera,
            reference=self.reference,
        )

    def problems(self) -> list[str]:
        """What in this config the prior cannot be built or run with (empty when nothing)."""
        found = text_problems(self.text_width, self.heads, self.tokens) + self.unet().problems()
        if self.image_size % 16:  # 4x smaller latents, which the U-Net halves twice
            found.append(f"image_size {self.image_size} is not a multiple of 16")
        if self.vae_width % vae.GROUPS:
            found.append(f"vae_width {self.vae_width} is not a multiple of {vae.GROUPS}")
        for name in ("latent_mean", "latent_std"):
            if len(getattr(self, name)) not in (0, self.latent_channels):
                found.append(
                    f"{name} has {len(getattr(self, name))} values for "
                    f"latent_channels {self.latent_channels}"
                )
        return found


class BuiltinLatentPrior(BuiltinPrior):
    """A latent-space prior over the builtin world's captions, at 128²."""

    space = "latent"
    guidance_scale = 5.0
    coarse_guidance_scale = 3.0
    sample_guidance_scale = 5.0

    def __init__(self, config: LatentConfig = LatentConfig()) -> None:
        super().__init__(config)
        self.vae = VAE(config.vae())
        side = config.image_size // 4
        self.latent_shape = (config.latent_channels, side, side)

    def encode_images(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B C h w"]:
        """Normalized latent means, differentiable through the encoder."""
        mean, std = self._statistics(images)
        return (self.vae.encode(images * 2 - 1)[0] - mean) / std

    def decode_latents(self, latents: Float[Tensor, "B C h w"]) -> Float[Tensor, "B 3 H W"]:
        """Images in [0, 1] of normalized latents."""
        mean, std = self._statistics(latents)
        return ((self.vae.decode(latents * std + mean) + 1) / 2).clamp(0, 1)

    def _statistics(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """Per-channel latent mean and standard deviation, shaped (1, C, 1, 1)."""
        c = self.config.latent_channels
        mean = self.config.latent_mean or (0.0,) * c
        std = self.config.latent_std or (1.0,) * c
        shape = (1, c, 1, 1)
        return (
            torch.tensor(mean, dtype=like.dtype, device=like.device).view(shape),
            torch.tensor(std, dtype=like.dtype, device=like.device).view(shape),
        )

    def modules(self) -> Mapping[str, nn.Module]:
        return {**super().modules(), "vae": self.vae}


BRANCHES = ("camera.",)
"""The U-Net's parameters that `with_branches` may add (each starts where it changes nothing)."""
OLD_REFERENCE = (
    "reference_encoder.",
    "denoiser.referenced.",
    "denoiser.attend2_reference.",
    "denoiser.attend3_reference.",
)
"""The reference conditioning's modules in the layout before `reference_as_prompt`."""


def old_reference(name: str) -> bool:
    """In a file of the layout before `reference_as_prompt`: whether a checkpoint tensor or
    parameter name (a weight, its moving average or its optimizer state) belongs to its
    reference conditioning."""
    return name.removeprefix("ema.").removeprefix("optim.").startswith(OLD_REFERENCE)


def with_branches(
    prior: BuiltinPrior, camera: bool = False, reference: bool = False
) -> BuiltinPrior:
    """A copy of a builtin prior with a camera branch and/or reference conditioning added (what
    it has already, it keeps): its weights, a camera branch whose output starts at zero and a
    fresh reference encoder, so that it predicts exactly what `prior` does wherever no camera
    and no reference is given, until they are trained."""
    config = replace(
        prior.config,
        camera=prior.config.camera or camera,
        reference=prior.config.reference or reference,
    )
    grown = type(prior)(config)
    for name, module in prior.modules().items():
        missing, unexpected = grown.modules()[name].load_state_dict(
            module.state_dict(), strict=False
        )
        if unexpected or any(not key.startswith(BRANCHES) for key in missing):
            raise ValueError(f"with_branches: {name} does not fit ({(unexpected or missing)[0]})")
    return grown


# What a training recipe records as the stage of the last lineage record of the file it writes:
# the kind of a prior file is read from there.
PIXEL_RECIPE = "train-pixel"
LATENT_RECIPE = "train-latent"
VAE_RECIPE = "train-vae"  # an autoencoder alone: what a latent recipe starts from, not a prior


def load_builtin_prior(checkpoint, source: str) -> BuiltinPrior:
    """The prior stored in a `prior` checkpoint written by a training recipe (pixel or latent),
    with the moving average of its weights where the file has one."""
    record = checkpoint.manifest.lineage[-1] if checkpoint.manifest.lineage else None
    stage = record.stage if record is not None else None
    if stage not in (PIXEL_RECIPE, LATENT_RECIPE):
        what = "an autoencoder, not a prior" if stage == VAE_RECIPE else None
        raise CheckpointError(
            f"{source}: {what or 'a prior checkpoint without a builtin prior config'}; "
            "give a file written by the builtin training recipes "
            "(`python -m training pixel|latent` in the m3d repository)"
        )
    recorded = record.config.get("prior")
    if not isinstance(recorded, dict):
        raise CheckpointError(f"{source}: damaged: its {stage} record has no 'prior' config")
    recorded = {"tokens": [], **recorded}  # files from before personalize added identifiers

    def stored(name: str) -> str:  # the moving average of its weights where the file has one
        averaged = any(k.startswith(f"ema.{name}.") for k in checkpoint.tensors)
        return f"ema.{name}" if averaged else name

    return builtin_prior(
        recorded,
        stage == LATENT_RECIPE,
        checkpoint.tensors,
        stored,
        source,
        "(give a file written by the builtin training recipes)",
    )


def builtin_prior(recorded, latent: bool, tensors, stored, source: str, hint: str):
    """A builtin prior built from its recorded config, its modules' weights loaded from the
    tensors under `stored(name)`, frozen (a fine-tuner turns on what it trains). A config
    that builds no model or weights that do not fit it are a CheckpointError."""
    config = config_from_dict(LatentConfig if latent else BuiltinConfig, recorded, source)
    config, tensors = without_old_reference(config, tensors, source)
    if problems := config.problems():  # torch would fail building or running its modules
        raise CheckpointError(
            f"{source}: {'; '.join(problems)}; its prior config builds no model {hint}"
        )
    prior = BuiltinLatentPrior(config) if latent else BuiltinPixelPrior(config)
    for name, module in prior.modules().items():
        load_weights(module, stored(name), tensors, source)
        module.eval().requires_grad_(False)
    return prior


def without_old_reference(config, tensors: Mapping[str, Tensor], source: str):
    """A prior config and its tensors as they load: those of a file whose image conditioning is
    of the layout before `reference_as_prompt` (its own attention layers), without it (a
    warning says so; `python -m training ... --reference` trains it anew), else as they are."""
    if config.reference_as_prompt:
        return config, tensors
    if config.reference:
        log.warning(
            "%s: its image conditioning is of an older layout and is left out (--style and "
            "--reference refuse it); fine-tune it with `python -m training pixel|latent "
            "--init FILE --reference` for a prior that reads images",
            source,
        )
    kept = {k: v for k, v in tensors.items() if not old_reference(k)}
    return replace(config, reference=False, reference_as_prompt=True), kept


def load_weights(module: nn.Module, name: str, tensors: Mapping[str, Tensor], source: str) -> None:
    """Load the tensors stored under `name.` into `module`; any mismatch is a CheckpointError."""
    state = {k[len(name) + 1 :]: v.float() for k, v in tensors.items() if k.startswith(f"{name}.")}
    try:
        missing, unexpected = module.load_state_dict(state, strict=False)
    except RuntimeError as error:  # a weight of another shape than its config builds
        detail = str(error).strip().splitlines()[-1].strip()
        raise CheckpointError(
            f"{source}: {name} weights do not match its config ({detail})"
        ) from None
    if missing or unexpected:
        raise CheckpointError(
            f"{source}: {name} weights do not match its config ({(missing or unexpected)[0]})"
        )

"""The Prior protocol: what every prior (builtin, diffusers, ONNX) gives score distillation.

A prior encodes prompts and images and predicts noise; SDS (m3d.priors.sds) and fine-tuning
(DreamBooth, `m3d personalize`) are written against this protocol only, so that they work on any
prior. `modules()` names the torch modules a fine-tuner may train and a prior file stores (a
`prior` checkpoint keeps their weights under ``<name>.``).

Beyond the text, a stage gives every prediction the views' cameras (`Cameras.conditioning`:
elevation, azimuth, distance and focal per view). A camera-aware prior (`camera_aware`) reads
them; the others ignore them and know a view only by the words of its view-dependent prompt,
which every stage also writes.

A prior works in one space: a `PixelPrior` denoises images, a `LatentPrior` the latents of its
autoencoder (which it also decodes, for sampling). Everything a stage reads of a prior is
declared here.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import torch
from jaxtyping import Float, Int
from torch import Tensor

from m3d.priors.schedule import NoiseSchedule


@dataclass(frozen=True)
class PromptEmbedding:
    """Conditional and unconditional (negative-prompt) embeddings, one row per view."""

    cond: Tensor
    uncond: Tensor


@runtime_checkable
class Prior(Protocol):
    """A text-conditioned diffusion model seen as a source of scores."""

    space: Literal["pixel", "latent"]
    image_size: int  # images are resized to image_size x image_size before encode_images
    schedule: NoiseSchedule
    guidance_scale: float
    """The SDS guidance the edit and refine stages use with this prior unless they are given
    one (a stage config's `guidance_scale`, `--guidance-scale`)."""
    coarse_guidance_scale: float
    """The coarse stage's guidance (its timesteps reach higher noise, t up to 0.98), unless it
    is given one; `guidance_scale` where the prior has no other."""
    sample_guidance_scale: float
    """The guidance `m3d prior sample` draws samples with unless it is given one."""
    camera_aware: bool
    """Whether `predict_noise` reads its `camera` (else it is ignored)."""
    image_conditioned: bool
    """Whether the prior reads reference images: `encode_references`, and `predict_noise`'s
    `reference` (the paper's image conditioning: a style or content image)."""

    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> PromptEmbedding:
        """Embeddings of each view's prompt and negative prompt; unknown words: InputError."""
        ...

    def encode_images(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B C h w"]:
        """Images in [0, 1] into the denoiser's space, differentiably (latent: by the encoder)."""
        ...

    def predict_noise(
        self,
        noisy: Float[Tensor, "B C h w"],
        t: Int[Tensor, " B"],
        embedding: Tensor,
        camera: Float[Tensor, "B 4"] | None = None,
        reference: Tensor | None = None,
    ) -> Float[Tensor, "B C h w"]:
        """The denoiser's noise prediction (SDS calls it without gradients), given each view's
        camera where known (None, or a row at distance 0: unknown) and, for an image-conditioned
        prior, each view's reference (rows of `encode_references`; None, or a row of zeros:
        none)."""
        ...

    def encode_references(self, images: Float[Tensor, "B 3 H W"]) -> Tensor:
        """Reference images in [0, 1] as what `predict_noise` reads (image-conditioned priors;
        the others raise ValueError)."""
        ...

    def modules(self) -> Mapping[str, torch.nn.Module]:
        """The trainable parts by name (for example denoiser, text_encoder, vae)."""
        ...


@runtime_checkable
class PixelPrior(Prior, Protocol):
    """A prior that denoises images (in [-1, 1], at `image_size`)."""

    space: Literal["pixel"]
    beside_guidance_scale: float
    """Its SDS guidance where it scores beside a latent prior (refine's and edit's
    `pixel_guidance_scale`), unless it is given one."""


@runtime_checkable
class LatentPrior(Prior, Protocol):
    """A prior that denoises the latents of its autoencoder; `encode_images` differentiates
    the encoder."""

    space: Literal["latent"]
    latent_shape: tuple[int, int, int]
    """(channels, height, width) of the latents of an `image_size` image."""

    def decode_latents(self, latents: Float[Tensor, "B C h w"]) -> Float[Tensor, "B 3 H W"]:
        """Images in [0, 1] of latents (for sampling; not differentiated)."""
        ...


def view_prompts(prompt: str, views: Sequence[str]) -> list[str]:
    """DreamFusion's view-dependent prompts: 'a red cube, front view' for each camera's label."""
    return [f"{prompt}, {view} view" for view in views]


def add_noise(schedule: NoiseSchedule, x: Tensor, noise: Tensor, t: Int[Tensor, " B"]) -> Tensor:
    """x_t = sqrt(abar_t) x + sqrt(1 - abar_t) noise."""
    abar = schedule.alphas_cumprod.to(x.device)[t].view(-1, *([1] * (x.dim() - 1))).to(x.dtype)
    return abar.sqrt() * x + (1 - abar).sqrt() * noise


def denoising_loss(
    prior: Prior,
    images: Float[Tensor, "B 3 H W"],
    prompts: Sequence[str],
    generator: torch.Generator,
    camera: Float[Tensor, "B 4"] | None = None,
    reference: Tensor | None = None,
) -> Tensor:
    """The diffusion training objective (noise-prediction MSE), differentiable in the denoiser.

    What fine-tuning (DreamBooth) minimizes on the subject's images and on class images.
    """
    x = prior.encode_images(images)
    return noise_prediction_loss(prior, x, prompts, generator, camera=camera, reference=reference)


def noise_prediction_loss(
    prior: Prior,
    x: Float[Tensor, "B C h w"],
    prompts: Sequence[str],
    generator: torch.Generator,
    min_snr: float = 0.0,
    camera: Float[Tensor, "B 4"] | None = None,
    reference: Tensor | None = None,
) -> Tensor:
    """The same objective on inputs already in the denoiser's space (encoded latents).

    `min_snr` > 0 weights each sample by min(SNR_t, min_snr) / SNR_t (Min-SNR-γ, Hang et al.
    2023), which keeps the low-noise steps, whose noise is hardest to predict and least
    dependent on the prompt, from dominating the gradient."""
    t = torch.randint(0, prior.schedule.steps, (x.shape[0],), generator=generator).to(x.device)
    noise = torch.randn(x.shape, generator=generator, dtype=x.dtype).to(x.device)
    embedding = prior.encode_prompts(prompts, [""] * len(prompts)).cond
    noisy = add_noise(prior.schedule, x, noise, t)
    camera = None if camera is None else camera.to(x)
    if reference is None:
        predicted = prior.predict_noise(noisy, t, embedding, camera)
    else:
        predicted = prior.predict_noise(noisy, t, embedding, camera, reference.to(x))
    if not min_snr:
        return torch.nn.functional.mse_loss(predicted, noise)
    abar = prior.schedule.alphas_cumprod.to(x.device)[t]
    snr = abar / (1 - abar)
    weight = (snr.clamp(max=min_snr) / snr).to(x.dtype)
    return (weight * (predicted - noise).square().flatten(1).mean(1)).mean()

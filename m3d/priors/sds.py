"""Score distillation sampling (DreamFusion; Magic3D's settings in the stage configs).

`sds` returns a loss whose backward gives exactly

    d loss / d theta = (1 / B) * sum_b w(t_b) * (eps_hat_b - eps_b) . d x_b / d theta

where x_b is the b-th view in the prior's space (pixels mapped to [-1, 1], or latents through
the differentiable encoder), eps_b the noise added, and eps_hat_b the classifier-free-guided
prediction of the denoiser, which is never differentiated.
"""

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from m3d.priors.protocol import Prior, PromptEmbedding, add_noise
from m3d.priors.schedule import TimestepRange


@dataclass(frozen=True)
class SDSConfig:
    """How score distillation turns a prior into a loss (a stage's config sets the first three:
    m3d.stages.sds_loop.sds_config)."""

    guidance_scale: float
    timesteps: TimestepRange
    weighting: str
    grad_clip: float | None = None  # clamp each element of w (eps_hat - eps) to +-grad_clip
    score: str = "sds"  # or "ism" (m3d.priors.ism: noise from the view's own DDIM inversion)
    interval: int = 0  # ism: timesteps from the inverted x_s to the scored x_t
    inversion_steps: int = 1  # ism: DDIM steps from the view up to x_s
    style_weights: tuple[float, float] | None = None
    """With a reference: the extended guidance's (w_text, w_joint), in the prior's own guidance
    units (the paper's 50, 50 of 100 is half and half of `guidance_scale`)."""
    style_below: float = 0.5
    """The reference guides only below this fraction of the schedule (the paper's threshold)."""


@dataclass(frozen=True)
class SDSOutput:
    """The loss to backpropagate and what went into it, for logging and tests."""

    loss: Tensor
    t: Int[Tensor, " B"]
    noise: Tensor
    gradient: Tensor  # w (eps_hat - eps), clipped, in the prior's space
    finite: bool  # False: the prediction had NaN/Inf, the gradient was zeroed


def sds(
    prior: Prior,
    images: Float[Tensor, "B 3 H W"],
    prompts: Sequence[str],
    config: SDSConfig,
    generator: torch.Generator,
    negative: Sequence[str] | None = None,
    iteration: int = 0,
    camera: Float[Tensor, "B 4"] | None = None,
    reference: Tensor | None = None,
) -> SDSOutput:
    """The SDS loss of rendered views (images in [0, 1]), one prompt (and, where known, one
    camera: `Cameras.conditioning`, and one reference: rows of the prior's `encode_references`)
    per view."""
    # 1. Into the prior's space, with gradients; timesteps; the prompts' embeddings.
    x, t, embedding = scored_views(prior, images, prompts, config, generator, negative, iteration)
    batch = x.shape[0]
    # 2. Noise, from the generator after the timesteps (on the CPU: equal seeds, equal draws).
    noise = torch.randn(x.shape, generator=generator, dtype=x.dtype).to(x.device)
    # 3. The guided prediction on the noisy views against the noise: w(t) (eps_hat - eps).
    with torch.no_grad():
        noisy = add_noise(prior.schedule, x.detach(), noise, t)
        gradient, finite = guided_residual(
            prior, config, noisy, t, embedding, noise, camera, reference
        )
    # 4. A surrogate whose gradient with respect to x is exactly gradient / B.
    loss = (gradient * x).sum() / batch
    return SDSOutput(loss=loss, t=t, noise=noise, gradient=gradient, finite=finite)


def scored_views(
    prior: Prior,
    images: Tensor,
    prompts: Sequence[str],
    config: SDSConfig,
    generator: torch.Generator,
    negative: Sequence[str] | None,
    iteration: int,
) -> tuple[Tensor, Tensor, PromptEmbedding]:
    """What every scorer starts from: the views (images in [0, 1], one prompt each) resized to
    the prior's size and brought into its space with gradients (latent priors differentiate
    their encoder), a timestep for each from the generator, and the prompts' embeddings."""
    if len(prompts) != images.shape[0]:
        raise ValueError(f"score distillation: {len(prompts)} prompts for {images.shape[0]} views")
    if images.shape[-1] != prior.image_size or images.shape[-2] != prior.image_size:
        images = F.interpolate(
            images, size=(prior.image_size,) * 2, mode="bilinear", align_corners=False
        )
    x = prior.encode_images(images)
    batch = x.shape[0]
    t = config.timesteps.sample(batch, prior.schedule.steps, iteration, generator).to(x.device)
    return x, t, prior.encode_prompts(list(prompts), list(negative or [""] * batch))


def guided_residual(
    prior: Prior,
    config: SDSConfig,
    noisy: Tensor,
    t: Tensor,
    embedding,
    target: Tensor,
    camera: Tensor | None = None,
    reference: Tensor | None = None,
) -> tuple[Tensor, bool]:
    """w(t) (eps_hat - target) with eps_hat the classifier-free-guided prediction on `noisy`
    (one batch of unconditional and conditional, all given the views' cameras), clipped, and
    whether it was finite (if not, it is zeroed).

    With a `reference` and `config.style_weights` (w_text, w_joint), the paper's extended
    guidance: eps_hat = eps(∅) + w_text [eps(text) − eps(∅)] + w_joint [eps(text, image) −
    eps(∅)], the joint term's eps(text, image) taken only at timesteps below `style_below` of
    the schedule (above it, eps(text): plain guidance at w_text + w_joint); the denoiser's batch
    grows by the views below the threshold only."""
    joint = reference is not None and config.style_weights is not None
    copies = [slice(None), slice(None)]  # the views of each copy: all, all (and those below)
    texts = [embedding.uncond, embedding.cond]
    if joint:
        rows = (t < config.style_below * prior.schedule.steps).nonzero()[:, 0].cpu()
        copies, texts = [*copies, rows], [*texts, embedding.cond]
    inputs = (
        torch.cat([noisy[r] for r in copies]),
        torch.cat([t[r] for r in copies]),
        torch.cat([text[r] for text, r in zip(texts, copies, strict=True)]),
        None if camera is None else torch.cat([camera[r] for r in copies]).to(noisy.device),
    )
    if not joint:
        uncond, cond = prior.predict_noise(*inputs).chunk(2)
        guided = uncond + config.guidance_scale * (cond - uncond)
    else:
        none = torch.zeros_like(reference)
        references = torch.cat([none, none, reference[rows]]).to(noisy.device)  # 0: no image
        predicted = prior.predict_noise(*inputs, references)
        batch = len(noisy)
        uncond, cond = predicted[:batch], predicted[batch : 2 * batch]
        both = cond.index_copy(0, rows.to(cond.device), predicted[2 * batch :])  # else eps(text)
        w_text, w_joint = config.style_weights
        guided = uncond + w_text * (cond - uncond) + w_joint * (both - uncond)
    weight = prior.schedule.weight(t, config.weighting).to(noisy.dtype)
    gradient = weight.view(-1, *([1] * (noisy.dim() - 1))) * (guided - target)
    if config.grad_clip is not None:
        gradient = gradient.clamp(-config.grad_clip, config.grad_clip)
    finite = bool(torch.isfinite(gradient).all())
    return (gradient if finite else torch.zeros_like(gradient)), finite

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
) -> SDSOutput:
    """The SDS loss of rendered views (images in [0, 1]), one prompt (and, where known, one
    camera: `Cameras.conditioning`) per view."""
    # 1. Into the prior's space, with gradients; timesteps; the prompts' embeddings.
    x, t, embedding = scored_views(prior, images, prompts, config, generator, negative, iteration)
    batch = x.shape[0]
    # 2. Noise, from the generator after the timesteps (on the CPU: equal seeds, equal draws).
    noise = torch.randn(x.shape, generator=generator, dtype=x.dtype).to(x.device)
    # 3. The guided prediction on the noisy views against the noise: w(t) (eps_hat - eps).
    with torch.no_grad():
        noisy = add_noise(prior.schedule, x.detach(), noise, t)
        gradient, finite = guided_residual(prior, config, noisy, t, embedding, noise, camera)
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
) -> tuple[Tensor, bool]:
    """w(t) (eps_hat - target) with eps_hat the classifier-free-guided prediction on `noisy`
    (one batch of unconditional and conditional, both given the views' cameras), clipped, and
    whether it was finite (if not, it is zeroed)."""
    both = prior.predict_noise(
        torch.cat([noisy, noisy]),
        torch.cat([t, t]),
        torch.cat([embedding.uncond, embedding.cond]),
        None if camera is None else torch.cat([camera, camera]).to(noisy.device),
    )
    uncond, cond = both.chunk(2)
    guided = uncond + config.guidance_scale * (cond - uncond)
    weight = prior.schedule.weight(t, config.weighting).to(noisy.dtype)
    gradient = weight.view(-1, *([1] * (noisy.dim() - 1))) * (guided - target)
    if config.grad_clip is not None:
        gradient = gradient.clamp(-config.grad_clip, config.grad_clip)
    finite = bool(torch.isfinite(gradient).all())
    return (gradient if finite else torch.zeros_like(gradient)), finite

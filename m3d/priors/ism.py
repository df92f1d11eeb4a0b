"""Interval score matching (LucidDreamer, Liang et al. 2024): score distillation whose noisy view
comes from the view itself, by deterministic DDIM inversion, instead of fresh noise.

SDS adds fresh Gaussian noise at every draw, so a detail that the prior may put in many places
(a stripe's phase, a dot's position) lands somewhere else each time and the texture learns the
average. ISM inverts the view x_0 with the unconditional prediction, in `inversion_steps` DDIM
steps up to s = t − `interval`, then one more step to t, and pulls with

    d loss / d theta = (1 / B) * sum_b w(t_b) * (eps_hat(x_t, t, y) - eps(x_s, s, empty))
                                              . d x_b / d theta

where eps_hat is the classifier-free-guided prediction at t and eps(x_s, s, empty) the
unconditional one that carried x_s to x_t. Both noisy latents are functions of the view, so the
same surface gives the same target from one draw to the next, and the detail already in the
texture is what the prior sharpens.
"""

from collections.abc import Sequence

import torch
from jaxtyping import Float, Int
from torch import Tensor

from m3d.priors.protocol import Prior
from m3d.priors.sds import SDSConfig, SDSOutput, guided_residual, scored_views


def interval_score(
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
    """The ISM loss of rendered views (images in [0, 1]), one prompt (and camera, and
    reference) per view; the inversion is unconditional, the reference guides the score only."""
    x, t, embedding = scored_views(prior, images, prompts, config, generator, negative, iteration)
    batch = x.shape[0]
    s = (t - config.interval).clamp_min(0)
    with torch.no_grad():
        plain = not any(negative or [])  # then the unconditional branch is the empty prompt
        empty = (
            embedding.uncond if plain else prior.encode_prompts(list(prompts), [""] * batch).uncond
        )
        camera = None if camera is None else camera.to(x.device)
        x_s = invert(prior, x.detach(), s, config.inversion_steps, empty, camera)
        eps_s = prior.predict_noise(x_s, s, empty, camera)
        x_t = ddim_step(prior, x_s, eps_s, s, t)
        gradient, finite = guided_residual(
            prior, config, x_t, t, embedding, eps_s, camera, reference
        )
    loss = (gradient * x).sum() / batch
    return SDSOutput(loss=loss, t=t, noise=eps_s, gradient=gradient, finite=finite)


def ddim_step(
    prior: Prior, x: Tensor, eps: Tensor, a: Int[Tensor, " B"], b: Int[Tensor, " B"]
) -> Tensor:
    """Deterministic DDIM from timestep a to b (either direction) with the noise estimate eps."""
    abar = prior.schedule.alphas_cumprod.to(x.device)
    shape = (-1, *([1] * (x.dim() - 1)))
    abar_a, abar_b = abar[a].view(shape).to(x.dtype), abar[b].view(shape).to(x.dtype)
    clean = (x - (1 - abar_a).sqrt() * eps) / abar_a.sqrt()
    return abar_b.sqrt() * clean + (1 - abar_b).sqrt() * eps


def invert(
    prior: Prior,
    x: Tensor,
    s: Int[Tensor, " B"],
    steps: int,
    empty: Tensor,
    camera: Tensor | None = None,
) -> Tensor:
    """x brought from timestep 0 up to s (per view) by `steps` unconditional DDIM steps."""
    if steps < 1:
        raise ValueError(f"invert: steps must be at least 1, not {steps}")
    times = [(s.double() * k / steps).round().long() for k in range(steps + 1)]
    for a, b in zip(times[:-1], times[1:], strict=True):
        x = ddim_step(prior, x, prior.predict_noise(x, a, empty, camera), a, b)
    return x

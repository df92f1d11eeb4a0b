"""Sampling from any prior (DDIM, deterministic for a seed): what a prior believes a prompt is."""

from collections.abc import Sequence

import torch
from jaxtyping import Float
from torch import Tensor

from m3d.priors.protocol import Prior, PromptEmbedding

LATENT_CLIP = 3.0


def sample_guidance(prior: Prior) -> float:
    """The classifier-free guidance `sample` uses unless told: the prior's own."""
    return float(prior.sample_guidance_scale)


@torch.no_grad()
def sample(
    prior: Prior,
    prompts: Sequence[str],
    generator: torch.Generator,
    steps: int = 50,
    guidance_scale: float | None = None,
    negative: Sequence[str] | None = None,
    camera: Float[Tensor, "B 4"] | None = None,
) -> Float[Tensor, "B 3 H W"]:
    """Images in [0, 1] for each prompt (seen from each row of `camera`, where given, by a
    camera-aware prior): deterministic DDIM (eta 0), classifier-free guidance (None: the
    prior's own, `sample_guidance`).

    A latent prior is sampled in its latent space (`latent_shape`) and decoded at the end
    (`decode_latents`). Predictions of x0 are clipped on the way: pixels to the image range,
    unit-variance latents to ±LATENT_CLIP (without it, the first steps' near-pure-noise
    predictions, amplified by 1/sqrt(abar_t), derail the builtin latent prior's samples).
    """
    batch, size, latent = len(prompts), prior.image_size, prior.space == "latent"
    shape = tuple(prior.latent_shape) if latent else (3, size, size)
    embedding = prior.encode_prompts(list(prompts), list(negative or [""] * batch))
    times = torch.linspace(prior.schedule.steps - 1, 0, steps).round().long().tolist()
    x = torch.randn(batch, *shape, generator=generator, dtype=torch.float64)
    scale = sample_guidance(prior) if guidance_scale is None else guidance_scale
    x = denoise(prior, x, embedding, times, scale, camera)
    if latent:
        return prior.decode_latents(x.float())
    return ((x + 1) / 2).clamp(0, 1).float()


@torch.no_grad()
def denoise(
    prior: Prior,
    x: Float[Tensor, "B C h w"],
    embedding: PromptEmbedding,
    times: Sequence[int],
    guidance_scale: float,
    camera: Float[Tensor, "B 4"] | None = None,
) -> Float[Tensor, "B C h w"]:
    """Deterministic DDIM from `x` (float64, at noise level times[0]) through `times` (falling)
    to a clean sample, with classifier-free guidance and `sample`'s clipping of x0."""
    latent = prior.space == "latent"
    abar = prior.schedule.alphas_cumprod.double()
    batch = len(x)
    for index, t in enumerate(times):
        step = torch.full((batch,), t, dtype=torch.long)
        both = prior.predict_noise(
            torch.cat([x, x]).float(),
            torch.cat([step, step]),
            torch.cat([embedding.uncond, embedding.cond]),
            None if camera is None else torch.cat([camera, camera]),
        ).double()
        uncond, cond = both.chunk(2)
        eps = uncond + guidance_scale * (cond - uncond)
        x0 = (x - (1 - abar[t]).sqrt() * eps) / abar[t].sqrt()
        x0 = x0.clamp(-LATENT_CLIP, LATENT_CLIP) if latent else x0.clamp(-1, 1)
        previous = (
            abar[times[index + 1]]
            if index + 1 < len(times)
            else torch.tensor(1.0, dtype=torch.float64)
        )
        x = previous.sqrt() * x0 + (1 - previous).sqrt() * eps
    return x

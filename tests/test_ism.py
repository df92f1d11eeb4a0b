"""Interval score matching, on the tiny priors of test_sds (no weights downloaded)."""

import torch
from test_sds import PROMPTS, TinyPrior

from m3d.priors.ism import ddim_step, interval_score, invert
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds


def _config(**changes):
    fields = dict(guidance_scale=7.5, timesteps=TimestepRange((0.2, 0.6)), weighting="sigma2")
    ism = dict(score="ism", interval=10, inversion_steps=3)
    return SDSConfig(**(fields | ism | changes))


def test_a_ddim_step_and_its_inverse_with_the_same_noise_estimate_return_the_latent():
    prior = TinyPrior("latent")
    x, eps = torch.randn(2, 4, 4, 4, dtype=torch.float64), torch.randn(2, 4, 4, 4).double()
    a, b = torch.tensor([3, 40]), torch.tensor([60, 41])
    there = ddim_step(prior, x, eps, a, b)
    assert torch.allclose(ddim_step(prior, there, eps, b, a), x, atol=1e-9)
    assert torch.allclose(ddim_step(prior, x, eps, a, a), x, atol=1e-12)


def test_a_ddim_step_moves_a_noised_latent_along_its_own_noise_to_the_other_level():
    prior = TinyPrior("latent")
    abar = prior.schedule.alphas_cumprod.double()
    clean, eps = torch.randn(2, 4, 4, 4, dtype=torch.float64), torch.randn(2, 4, 4, 4).double()
    a, b = torch.tensor([5, 70]), torch.tensor([60, 20])

    def noised(t):
        return (
            abar[t].sqrt().view(-1, 1, 1, 1) * clean + (1 - abar[t]).sqrt().view(-1, 1, 1, 1) * eps
        )

    assert torch.allclose(ddim_step(prior, noised(a), eps, a, b), noised(b), atol=1e-9)


def test_ism_backward_is_the_weighted_residual_against_the_inverted_noise():
    prior = TinyPrior("latent", size=8)
    theta = torch.randn(2, 3, 8, 8, dtype=torch.float64, requires_grad=True)
    config = _config()
    out = interval_score(
        prior, torch.sigmoid(theta), PROMPTS, config, torch.Generator().manual_seed(1)
    )
    out.loss.backward()

    def encode(t):
        return prior.encode_images(torch.sigmoid(t))

    with torch.no_grad():  # the same path, step by step
        x = encode(theta)
        empty = prior.encode_prompts(PROMPTS, ["", ""]).uncond
        s = out.t - config.interval
        times = [(s.double() * k / 3).round().long() for k in range(4)]
        for a, b in zip(times[:-1], times[1:], strict=True):
            x = ddim_step(prior, x, prior.predict_noise(x, a, empty), a, b)
        eps_s = prior.predict_noise(x, s, empty)
        x_t = ddim_step(prior, x, eps_s, s, out.t)
        embedding = prior.encode_prompts(PROMPTS, ["", ""])
        uncond = prior.predict_noise(x_t, out.t, embedding.uncond)
        cond = prior.predict_noise(x_t, out.t, embedding.cond)
        guided = uncond + config.guidance_scale * (cond - uncond)
        weight = prior.schedule.weight(out.t, "sigma2").view(-1, 1, 1, 1)
        residual = weight * (guided - eps_s)
    _, expected = torch.autograd.functional.vjp(encode, theta.detach(), residual / 2)
    assert torch.allclose(out.noise, eps_s, atol=1e-12)
    assert torch.allclose(theta.grad, expected, atol=1e-12)
    assert prior.vae.weight.grad is not None and prior.denoiser.weight.grad is None


def test_ism_pulls_a_view_the_same_way_at_every_draw_and_sds_does_not():
    prior = TinyPrior("latent", size=8)
    images = torch.rand(2, 3, 8, 8, dtype=torch.float64)
    fixed = TimestepRange((0.4, 0.4))
    ism = _config(timesteps=fixed, inversion_steps=2)
    plain = _config(timesteps=fixed, score="sds")
    draws = [torch.Generator().manual_seed(k) for k in (1, 2)]
    first, second = (interval_score(prior, images, PROMPTS, ism, g).gradient for g in draws)
    assert torch.allclose(first, second, atol=1e-12)
    draws = [torch.Generator().manual_seed(k) for k in (1, 2)]
    one, other = (sds(prior, images, PROMPTS, plain, g).gradient for g in draws)
    assert not torch.allclose(one, other, atol=1e-3)


def test_inversion_reaches_each_views_own_timestep():
    prior = TinyPrior("latent")
    x = torch.randn(2, 4, 4, 4, dtype=torch.float64)
    empty = prior.encode_prompts(["", ""], ["", ""]).uncond
    s = torch.tensor([0, 30])
    up = invert(prior, x, s, 3, empty)
    assert torch.allclose(up[0], x[0], atol=1e-12)  # s = 0: the view itself
    assert not torch.allclose(up[1], x[1], atol=1e-3)

"""The Prior protocol and score distillation, on tiny priors built here (no weights downloaded)."""

import pytest
import torch
from torch import nn

from m3d.errors import InputError
from m3d.priors.protocol import PromptEmbedding, add_noise, denoising_loss, view_prompts
from m3d.priors.schedule import NoiseSchedule, TimestepRange
from m3d.priors.sds import SDSConfig, sds


class TinyPrior:
    """A random-weight prior in the shape of the real ones: text encoder, optional VAE, denoiser."""

    def __init__(self, space: str = "pixel", size: int = 8, seed: int = 0, broken: bool = False):
        torch.manual_seed(seed)
        self.space, self.image_size, self.broken = space, size, broken
        self.schedule = NoiseSchedule.scaled_linear(100)
        self.guidance_scale = self.coarse_guidance_scale = 7.5
        self.sample_guidance_scale = 3.0
        self.camera_aware = self.image_conditioned = False
        self.vocabulary = {
            w: i for i, w in enumerate(["", "a", "red", "blue", "cube", "front", "side", "view,"])
        }
        self.text_encoder = nn.Embedding(len(self.vocabulary), 4).double()
        channels = 4 if space == "latent" else 3
        self.vae = nn.Conv2d(3, 4, 2, stride=2).double() if space == "latent" else None
        self.denoiser = nn.Conv2d(channels + 4, channels, 3, padding=1).double()

    def encode_prompts(self, prompts, negative):
        def encode(texts):
            ids = []
            for text in texts:
                words = text.replace(",", " ").split() or [""]
                unknown = [
                    w for w in words if w not in self.vocabulary and w + "," not in self.vocabulary
                ]
                if unknown:
                    raise InputError(f"unknown words {unknown}")
                ids.append(
                    torch.tensor(
                        [self.vocabulary.get(w, self.vocabulary.get(w + ",")) for w in words]
                    )
                )
            return torch.stack([self.text_encoder(i).mean(0) for i in ids])

        return PromptEmbedding(cond=encode(prompts), uncond=encode(negative))

    def encode_references(self, images):
        raise ValueError("no image conditioning")

    def encode_images(self, images):
        x = images * 2 - 1
        return self.vae(x) if self.vae is not None else x

    def predict_noise(self, noisy, t, embedding, camera=None, reference=None):
        condition = embedding[:, :, None, None].expand(-1, -1, *noisy.shape[2:])
        out = self.denoiser(torch.cat([noisy, condition], 1)) * (1 + t[:, None, None, None] / 100)
        return out * float("nan") if self.broken else out

    def modules(self):
        parts = {"denoiser": self.denoiser, "text_encoder": self.text_encoder}
        return parts | ({"vae": self.vae} if self.vae is not None else {})


PROMPTS = ["a red cube, front view", "a red cube, side view"]


def _guided(prior, x, out, config, negative=("", "")):
    """The expected w(t) (eps_hat - eps), computed directly from the prior."""
    embedding = prior.encode_prompts(PROMPTS, list(negative))
    noisy = add_noise(prior.schedule, x, out.noise, out.t)
    uncond = prior.predict_noise(noisy, out.t, embedding.uncond)
    cond = prior.predict_noise(noisy, out.t, embedding.cond)
    guided = uncond + config.guidance_scale * (cond - uncond)
    return prior.schedule.weight(out.t, config.weighting).view(-1, 1, 1, 1) * (guided - out.noise)


@pytest.mark.parametrize("weighting", ["uniform", "sigma2", "one-minus-alpha-bar"])
def test_pixel_sds_backward_is_exactly_the_weighted_residual(weighting):
    prior = TinyPrior("pixel")
    theta = torch.randn(2, 3, 8, 8, dtype=torch.float64, requires_grad=True)
    config = SDSConfig(guidance_scale=7.5, timesteps=TimestepRange((0.1, 0.9)), weighting=weighting)
    out = sds(prior, torch.sigmoid(theta), PROMPTS, config, torch.Generator().manual_seed(3))
    out.loss.backward()
    with torch.no_grad():
        expected_residual = _guided(prior, 2 * torch.sigmoid(theta) - 1, out, config)
        s = torch.sigmoid(theta)
        expected = (
            expected_residual * 2 * s * (1 - s) / 2
        )  # dx/dtheta = 2 s (1 - s); mean over 2 views
    assert torch.allclose(out.gradient, expected_residual, atol=1e-12)
    assert torch.allclose(theta.grad, expected, atol=1e-12)
    assert all(p.grad is None for p in prior.denoiser.parameters()), (
        "the denoiser is never differentiated"
    )


def test_latent_sds_differentiates_the_encoder_only():
    prior = TinyPrior("latent", size=8)
    theta = torch.randn(2, 3, 16, 16, dtype=torch.float64, requires_grad=True)  # resized to 8x8
    config = SDSConfig(
        guidance_scale=20.0, timesteps=TimestepRange((0.02, 0.5)), weighting="sigma2"
    )
    out = sds(prior, torch.sigmoid(theta), PROMPTS, config, torch.Generator().manual_seed(5))
    out.loss.backward()

    def encode(t):
        images = torch.nn.functional.interpolate(
            torch.sigmoid(t), size=(8, 8), mode="bilinear", align_corners=False
        )
        return prior.encode_images(images)

    with torch.no_grad():
        residual = _guided(prior, encode(theta), out, config)
    _, expected = torch.autograd.functional.vjp(encode, theta.detach(), residual / 2)
    assert out.noise.shape == (2, 4, 4, 4)
    assert torch.allclose(theta.grad, expected, atol=1e-12)
    assert prior.vae.weight.grad is not None and prior.denoiser.weight.grad is None


def test_negative_prompt_is_the_unconditional_branch():
    prior = TinyPrior("pixel")
    images = torch.rand(2, 3, 8, 8, dtype=torch.float64)
    config = SDSConfig(5.0, TimestepRange(), "uniform")
    plain = sds(prior, images, PROMPTS, config, torch.Generator().manual_seed(1))
    negative = sds(
        prior, images, PROMPTS, config, torch.Generator().manual_seed(1), negative=["blue", "blue"]
    )
    assert torch.equal(plain.noise, negative.noise) and not torch.allclose(
        plain.gradient, negative.gradient
    )
    x = images * 2 - 1
    assert torch.allclose(
        negative.gradient, _guided(prior, x, negative, config, ("blue", "blue")), atol=1e-12
    )


def test_timesteps_stay_in_range_and_anneal():
    schedule = TimestepRange((0.02, 0.98), (0.02, 0.5), anneal_iters=100)
    assert (
        schedule.at(0) == (0.02, 0.98)
        and schedule.at(100) == (0.02, 0.5)
        and schedule.at(500) == (0.02, 0.5)
    )
    assert schedule.at(50) == pytest.approx((0.02, 0.74))
    t = schedule.sample(5000, 1000, 100, torch.Generator().manual_seed(0))
    assert t.min() >= 19 and t.max() <= 499 and t.float().std() > 100


def test_weightings_follow_the_schedule():
    schedule = NoiseSchedule.scaled_linear(1000)
    t = torch.tensor([20, 500, 980])
    abar = schedule.alphas_cumprod[t]
    assert torch.equal(schedule.weight(t, "uniform"), torch.ones(3))
    assert torch.allclose(schedule.weight(t, "one-minus-alpha-bar"), 1 - abar)
    assert torch.allclose(schedule.weight(t, "sigma2"), (1 - abar) / abar)
    with pytest.raises(ValueError, match="unknown SDS weighting"):
        schedule.weight(t, "fancy")


def test_clipping_and_the_nan_guard():
    theta = torch.randn(2, 3, 8, 8, dtype=torch.float64, requires_grad=True)
    clipped = sds(
        TinyPrior(),
        torch.sigmoid(theta),
        PROMPTS,
        SDSConfig(100.0, TimestepRange(), "uniform", grad_clip=0.01),
        torch.Generator().manual_seed(0),
    )
    assert clipped.gradient.abs().max() <= 0.01 and clipped.finite
    broken = sds(
        TinyPrior(broken=True),
        torch.sigmoid(theta),
        PROMPTS,
        SDSConfig(100.0, TimestepRange(), "uniform"),
        torch.Generator().manual_seed(0),
    )
    broken.loss.backward()
    assert not broken.finite and torch.equal(theta.grad, torch.zeros_like(theta))


def test_view_prompts_and_prompt_errors():
    assert view_prompts("a red cube", ["front", "overhead"]) == [
        "a red cube, front view",
        "a red cube, overhead view",
    ]
    with pytest.raises(InputError):
        sds(
            TinyPrior(),
            torch.rand(1, 3, 8, 8, dtype=torch.float64),
            ["a green cube"],
            SDSConfig(100.0, TimestepRange(), "uniform"),
            torch.Generator().manual_seed(0),
        )


def test_denoising_loss_trains_the_denoiser():
    prior = TinyPrior()
    images = torch.rand(2, 3, 8, 8, dtype=torch.float64)
    loss = denoising_loss(
        prior, images, ["a red cube", "a blue cube"], torch.Generator().manual_seed(0)
    )
    loss.backward()
    assert torch.isfinite(loss) and prior.denoiser.weight.grad.abs().sum() > 0
    assert set(prior.modules()) == {"denoiser", "text_encoder"}


def test_min_snr_weighting_scales_each_sample_by_its_clamped_snr():
    from m3d.priors.protocol import noise_prediction_loss

    prior = TinyPrior()
    x = torch.rand(4, 3, 8, 8, dtype=torch.float64) * 2 - 1
    prompts = ["a red cube"] * 4
    plain = noise_prediction_loss(prior, x, prompts, torch.Generator().manual_seed(5))
    huge = noise_prediction_loss(prior, x, prompts, torch.Generator().manual_seed(5), 1e12)
    assert torch.allclose(plain, huge), "a cap above every SNR changes nothing"
    # The same draws, by hand: t, then noise, from the generator.
    generator = torch.Generator().manual_seed(5)
    t = torch.randint(0, prior.schedule.steps, (4,), generator=generator)
    noise = torch.randn(x.shape, generator=generator, dtype=x.dtype)
    predicted = prior.predict_noise(
        add_noise(prior.schedule, x, noise, t), t, prior.encode_prompts(prompts, [""] * 4).cond
    )
    abar = prior.schedule.alphas_cumprod[t]
    snr = abar / (1 - abar)
    weight = torch.minimum(snr, torch.tensor(2.0)) / snr
    expected = (weight * (predicted - noise).square().mean((1, 2, 3))).mean()
    capped = noise_prediction_loss(prior, x, prompts, torch.Generator().manual_seed(5), 2.0)
    assert torch.allclose(capped, expected) and capped < plain

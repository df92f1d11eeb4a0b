"""The builtin latent prior's autoencoder: a small convolutional VAE with 4x downsampling.

Images in [-1, 1] become latents of `latent_channels` x H/4 x W/4 (128² renders: 4 x 32 x 32),
the way Stable Diffusion's VAE turns 512² images into 64² latents (8x there; 4x here, so that the
world's patterns, a few pixels per period at 128², survive). The encoder is differentiated by
score distillation, so it is kept small; latents are scaled by `latent_scale` (one over their
standard deviation on training renders, measured after training) so that the denoiser sees
unit-variance inputs, as SD's 0.18215 does.
"""

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn


@dataclass(frozen=True)
class VAEConfig:
    """Shape of the autoencoder (stored in a prior file to rebuild it)."""

    widths: tuple[int, int, int] = (16, 32, 64)
    """Channels at full, half and quarter resolution."""
    latent_channels: int = 4
    """Channels of the latent image."""
    latent_scale: float = 1.0
    """Factor applied to the encoder's mean so that latents have unit variance."""


class VAE(nn.Module):
    """encode: image -> (mean, log-variance); decode: latent -> image."""

    def __init__(self, config: VAEConfig = VAEConfig()) -> None:
        super().__init__()
        w1, w2, w3 = config.widths
        c = config.latent_channels
        self.config = config
        self.encoder = nn.Sequential(
            nn.Conv2d(3, w1, 3, padding=1),
            Residual(w1),
            nn.Conv2d(w1, w2, 3, 2, 1),
            Residual(w2),
            nn.Conv2d(w2, w3, 3, 2, 1),
            Residual(w3),
            nn.GroupNorm(8, w3),
            nn.SiLU(),
            nn.Conv2d(w3, 2 * c, 3, padding=1),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(c, w3, 3, padding=1),
            Residual(w3),
            Residual(w3),
            Upsample(w3, w2),
            Residual(w2),
            Upsample(w2, w1),
            Residual(w1),
            nn.GroupNorm(8, w1),
            nn.SiLU(),
            nn.Conv2d(w1, 3, 3, padding=1),
        )

    def encode(
        self, images: Float[Tensor, "B 3 H W"]
    ) -> tuple[Float[Tensor, "B C h w"], Float[Tensor, "B C h w"]]:
        """Mean and log-variance of the (unscaled) latent of images in [-1, 1]."""
        mean, log_variance = self.encoder(images).chunk(2, 1)
        return mean, log_variance.clamp(-30, 20)

    def decode(self, latents: Float[Tensor, "B C h w"]) -> Float[Tensor, "B 3 H W"]:
        """Images in [-1, 1] (not clamped) of unscaled latents."""
        return self.decoder(latents)


class Residual(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.GroupNorm(8, width),
            nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.GroupNorm(8, width),
            nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


class Upsample(nn.Module):
    def __init__(self, inputs: int, outputs: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(inputs, outputs, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


def vae_loss(
    vae: VAE, images: Float[Tensor, "B 3 H W"], kl_weight: float, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """(training loss, reconstruction L1) of images in [-1, 1]: L1 + MSE + a small KL term."""
    mean, log_variance = vae.encode(images)
    noise = torch.randn(mean.shape, generator=generator).to(mean)
    latents = mean + (0.5 * log_variance).exp() * noise
    decoded = vae.decode(latents)
    l1 = (decoded - images).abs().mean()
    kl = 0.5 * (mean.square() + log_variance.exp() - 1 - log_variance).mean()
    return l1 + F.mse_loss(decoded, images) + kl_weight * kl, l1


def psnr(a: Float[Tensor, "B 3 H W"], b: Float[Tensor, "B 3 H W"]) -> float:
    """Peak signal-to-noise ratio (dB) of images in [0, 1]."""
    mse = F.mse_loss(a.clamp(0, 1), b.clamp(0, 1)).item()
    return 10 * torch.log10(torch.tensor(1.0 / max(mse, 1e-12))).item()

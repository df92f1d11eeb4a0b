"""The builtin latent prior's autoencoder: a small convolutional VAE with 4x downsampling.

Images in [-1, 1] become latents of `latent_channels` x H/4 x W/4 (128² renders: 8 x 32 x 32),
the way Stable Diffusion's VAE turns 512² images into 64² latents (8x there; 4x here, so that the
world's patterns, a few pixels per period at 128², survive). The encoder is differentiated by
score distillation, so it is kept small; latents are scaled by `latent_scale` (one over their
standard deviation on training renders, measured after training) so that the denoiser sees
unit-variance inputs, as SD's 0.18215 does.
"""

from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from m3d.formats.configs import Between
from m3d.priors.builtin.unet import GROUPS


@dataclass(frozen=True)
class VAEConfig:
    """Shape of the autoencoder (stored in a prior file to rebuild it)."""

    width: Annotated[int, Between(1, 2048)] = 96
    """Channels of the convolutions, all at a quarter of the image resolution."""
    blocks: Annotated[int, Between(0, 64)] = 2
    """Residual blocks in the encoder and in the decoder."""
    latent_channels: Annotated[int, Between(1, 256)] = 8
    """Channels of the latent image."""
    latent_scale: float = 1.0
    """Factor applied to the encoder's mean so that latents have unit variance."""


class VAE(nn.Module):
    """encode: image -> (mean, log-variance); decode: latent -> image.

    Both halves work at a quarter of the image's resolution: the encoder folds each 4 x 4 block
    of pixels into 48 channels (pixel unshuffle) before its convolutions, the decoder unfolds
    48 channels back into pixels at the end, so the network is cheap enough to differentiate at
    every score-distillation step. Eight latent channels per block keep the world's 3- to
    7-pixel patterns, which four (Stable Diffusion's count, at 8x) lose.
    """

    def __init__(self, config: VAEConfig = VAEConfig()) -> None:
        super().__init__()
        w, c = config.width, config.latent_channels
        self.config = config
        self.encoder = nn.Sequential(
            nn.PixelUnshuffle(4),
            nn.Conv2d(48, w, 3, padding=1),
            *[Residual(w) for _ in range(config.blocks)],
            nn.GroupNorm(GROUPS, w),
            nn.SiLU(),
            nn.Conv2d(w, 2 * c, 3, padding=1),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(c, w, 3, padding=1),
            *[Residual(w) for _ in range(config.blocks)],
            nn.GroupNorm(GROUPS, w),
            nn.SiLU(),
            nn.Conv2d(w, 48, 3, padding=1),
            nn.PixelShuffle(4),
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
            nn.GroupNorm(GROUPS, width),
            nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.GroupNorm(GROUPS, width),
            nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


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

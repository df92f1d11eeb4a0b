"""A small text-conditioned U-Net denoiser for the builtin priors (pixel and latent).

Three resolution levels with residual blocks modulated (FiLM) by the timestep and the pooled
prompt (and, in a camera-aware denoiser, the view's camera), and cross-attention to the prompt's
tokens at the two lowest levels. Sized by measurement
so that one SDS step (the guided pair of a view) stays within the coarse stage's CPU budget
(bench/priors.py, docs/performance.md).
"""

import math
from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor, nn

from m3d.formats.configs import Between
from m3d.priors.builtin.reference import as_prompt_tokens

Width = Annotated[int, Between(1, 2048)]  # channels of one U-Net level
GROUPS = 8  # groups of every group normalization: each level's width is a multiple of it
CAMERA_FEATURES = 6  # what the camera branch reads of a view's camera (`camera_features`)


@dataclass(frozen=True)
class UNetConfig:
    """Shape of the denoiser; stored in a prior file so the weights can be rebuilt."""

    channels: Annotated[int, Between(1, 256)] = 3  # image (pixel prior) or latent channels
    widths: tuple[Width, Width, Width] = (32, 64, 128)
    text_width: Annotated[int, Between(1, 4096)] = 64
    heads: Annotated[int, Between(1, 64)] = 4
    camera: bool = False  # a camera branch: the view's camera modulates the blocks too
    reference: bool = False  # a reference image's tokens read beside the prompt's

    def problems(self) -> list[str]:
        """What in this config the U-Net cannot be built with (empty when nothing): widths its
        group normalizations do not divide, heads that do not divide an attended width."""
        found = [
            f"widths[{i}] {w} is not a multiple of {GROUPS} (group normalization)"
            for i, w in enumerate(self.widths)
            if w % GROUPS
        ]
        return found + [
            f"heads {self.heads} does not divide widths[{i}] {self.widths[i]} (cross-attention)"
            for i in (1, 2)
            if self.widths[i] % self.heads
        ]


class UNet(nn.Module):
    """eps(x_t, t, text tokens[, camera]).

    A camera-aware U-Net adds an embedding of each view's camera (elevation, azimuth, distance,
    focal: m3d.render.cameras.Cameras.conditioning) to the timestep's. Its last layer starts at
    zero, so a camera branch added to trained weights changes nothing until it is trained; a
    row with distance 0 is no camera (its embedding is zero), which is also what a missing
    `camera` means.

    A reference-conditioned U-Net reads a reference image's tokens
    (m3d.priors.builtin.reference) beside the prompt's, in the same attention and pooling; a
    row of zero tokens is no reference, and it then predicts what it does without."""

    def __init__(self, config: UNetConfig) -> None:
        super().__init__()
        w1, w2, w3 = config.widths
        embed = 4 * w1
        self.config = config
        self.time = nn.Sequential(nn.Linear(w1, embed), nn.SiLU(), nn.Linear(embed, embed))
        self.pooled = nn.Linear(config.text_width, embed)
        if config.camera:
            self.camera = nn.Sequential(
                nn.Linear(CAMERA_FEATURES, embed), nn.SiLU(), nn.Linear(embed, embed)
            )
            nn.init.zeros_(self.camera[-1].weight), nn.init.zeros_(self.camera[-1].bias)
        self.stem = nn.Conv2d(config.channels, w1, 3, padding=1)
        self.down1, self.down2 = Block(w1, w1, embed), Block(w1, w2, embed)
        self.pool1, self.pool2 = nn.Conv2d(w1, w1, 3, 2, 1), nn.Conv2d(w2, w2, 3, 2, 1)
        self.attend2 = CrossAttention(w2, config.text_width, config.heads)
        self.middle = Block(w2, w3, embed)
        self.attend3 = CrossAttention(w3, config.text_width, config.heads)
        self.up2 = Block(w3 + w2, w2, embed)
        self.up1 = Block(w2 + w1, w1, embed)
        self.out = nn.Sequential(
            nn.GroupNorm(GROUPS, w1), nn.SiLU(), nn.Conv2d(w1, config.channels, 3, padding=1)
        )
        nn.init.zeros_(self.out[-1].weight), nn.init.zeros_(self.out[-1].bias)

    def forward(
        self,
        x: Float[Tensor, "B C H W"],
        t: Int[Tensor, " B"],
        text: Float[Tensor, "B L D"],
        camera: Float[Tensor, "B 4"] | None = None,
        reference: Float[Tensor, "B T D"] | None = None,
    ) -> Float[Tensor, "B C H W"]:
        if self.config.reference:
            text = as_prompt_tokens(text, reference)
        emb = self.time(_timestep_features(t, self.config.widths[0]).to(x.dtype))
        emb = emb + self.pooled(text.mean(1))
        if self.config.camera and camera is not None:
            camera = camera.to(x.dtype)
            present = (camera[:, 2:3] > 0).to(x.dtype)
            emb = emb + self.camera(camera_features(camera)) * present
        h1 = self.down1(self.stem(x), emb)  # H
        h2 = self.attend2(self.down2(self.pool1(h1), emb), text)  # H/2
        h3 = self.attend3(self.middle(self.pool2(h2), emb), text)  # H/4
        u2 = self.up2(torch.cat([F.interpolate(h3, scale_factor=2.0, mode="nearest"), h2], 1), emb)
        u1 = self.up1(torch.cat([F.interpolate(u2, scale_factor=2.0, mode="nearest"), h1], 1), emb)
        return self.out(u1)


class Block(nn.Module):
    """Residual block whose normalized features are scaled and shifted by the embedding."""

    def __init__(self, inputs: int, outputs: int, embed: int) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(GROUPS, inputs)
        self.conv1 = nn.Conv2d(inputs, outputs, 3, padding=1)
        self.film = nn.Linear(embed, 2 * outputs)
        self.norm2 = nn.GroupNorm(GROUPS, outputs)
        self.conv2 = nn.Conv2d(outputs, outputs, 3, padding=1)
        self.skip = nn.Conv2d(inputs, outputs, 1) if inputs != outputs else nn.Identity()

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        scale, shift = self.film(F.silu(emb))[:, :, None, None].chunk(2, 1)
        h = self.conv2(F.silu(self.norm2(h) * (1 + scale) + shift))
        return self.skip(x) + h


class CrossAttention(nn.Module):
    """Image features attend to the prompt's token embeddings (residual)."""

    def __init__(self, width: int, text_width: int, heads: int) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(GROUPS, width)
        self.attention = nn.MultiheadAttention(
            width, heads, kdim=text_width, vdim=text_width, batch_first=True
        )

    def forward(self, x: Tensor, text: Tensor) -> Tensor:
        b, c, h, w = x.shape
        query = self.norm(x).flatten(2).transpose(1, 2)  # (B, HW, C)
        attended, _ = self.attention(query, text, text, need_weights=False)
        return x + attended.transpose(1, 2).reshape(b, c, h, w)


def camera_features(camera: Float[Tensor, "B 4"]) -> Float[Tensor, "B 6"]:
    """What the camera branch reads of (elevation, azimuth, distance, focal) rows (degrees,
    world units, multiples of the image width): the angles' sines and cosines, and the distance
    and focal about the middle of the stages' ranges."""
    elevation, azimuth = camera[:, 0] * (math.pi / 180), camera[:, 1] * (math.pi / 180)
    return torch.stack(
        [
            elevation.sin(),
            elevation.cos(),
            azimuth.sin(),
            azimuth.cos(),
            camera[:, 2] - 1.75,
            camera[:, 3] - 1.0,
        ],
        dim=1,
    )


def _timestep_features(t: Tensor, width: int) -> Tensor:
    """Sinusoidal features of integer timesteps."""
    half = width // 2
    frequencies = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    angles = t.float()[:, None] * frequencies[None]
    return torch.cat([angles.sin(), angles.cos()], -1)

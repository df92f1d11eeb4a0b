"""The builtin priors' reference-image encoder: a style or content image as tokens.

A reference image (in [-1, 1], resized to REFERENCE_SIZE²) goes through three strided
convolutions to a 4 × 4 grid of features, each a token of the text width with a learned
position; the U-Net attends to them beside the prompt's tokens (decoupled cross-attention, as
IP-Adapter adds image tokens to Stable Diffusion). What the tokens mean is learned with the
prior: renders of another object in the target's colours and pattern (style), or of the same
object from the same side (content), with text and image dropped as classifier-free guidance
needs (training.recipes).
"""

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

REFERENCE_SIZE = 32
"""Side of the image the encoder reads (pixels)."""
TOKENS = 16
"""Tokens per reference: a 4 × 4 grid."""


class ReferenceEncoder(nn.Module):
    """Images in [-1, 1] (any square size) to (B, TOKENS, width) tokens."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(3, 32, 3, 2, 1),  # 16²
            nn.SiLU(),
            nn.Conv2d(32, 64, 3, 2, 1),  # 8²
            nn.SiLU(),
            nn.Conv2d(64, width, 3, 2, 1),  # 4²
        )
        self.position = nn.Parameter(torch.zeros(1, TOKENS, width))
        self.norm = nn.LayerNorm(width)

    def forward(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B T D"]:
        if images.shape[-1] != REFERENCE_SIZE or images.shape[-2] != REFERENCE_SIZE:
            images = F.interpolate(
                images, size=(REFERENCE_SIZE,) * 2, mode="bilinear", align_corners=False
            )
        features = self.convs(images).flatten(2).transpose(1, 2)  # (B, 16, width)
        return self.norm(features + self.position)

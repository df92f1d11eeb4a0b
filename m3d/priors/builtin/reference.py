"""The builtin priors' reference-image encoder: a style or content image as prompt tokens.

A reference image (in [-1, 1], resized to REFERENCE_SIZE²) goes through three strided
convolutions to a 4 × 4 grid of features and a small MLP to as many tokens of the text width as
a prompt has; the U-Net reads them beside the prompt's own tokens, in the same attention and
pooling (m3d.priors.builtin.unet), as IP-Adapter adds image tokens beside Stable Diffusion's
text. The training recipes fit them to the text encoder's tokens of the caption of the scene
the reference stands for (`fit_loss`), beside the denoising loss: a red striped image then
speaks to the denoiser as "red ... with stripes" does, from the first steps, and the denoising
loss refines what else it says. A style image is another object in the target's colours and
pattern (so its object words average out), a content image the same object from about the same
side (training.pools).
"""

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from m3d.priors.builtin.text import MAX_TOKENS

REFERENCE_SIZE = 32
"""Side of the image the encoder reads (pixels)."""
TOKENS = MAX_TOKENS
"""Tokens per reference: as many as a prompt's, so that either can stand for the other."""
GRID = 16
"""Features the convolutions leave: a 4 × 4 grid."""


class ReferenceEncoder(nn.Module):
    """Images in [-1, 1] (any square size) to (B, TOKENS, width) tokens."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.width = width
        self.convs = nn.Sequential(
            nn.Conv2d(3, 32, 3, 2, 1),  # 16²
            nn.SiLU(),
            nn.Conv2d(32, 64, 3, 2, 1),  # 8²
            nn.SiLU(),
            nn.Conv2d(64, width, 3, 2, 1),  # 4²
        )
        self.tokens = nn.Sequential(
            nn.SiLU(),
            nn.Linear(GRID * width, 4 * width),
            nn.SiLU(),
            nn.Linear(4 * width, TOKENS * width),
        )

    def forward(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B T D"]:
        if images.shape[-1] != REFERENCE_SIZE or images.shape[-2] != REFERENCE_SIZE:
            images = F.interpolate(
                images, size=(REFERENCE_SIZE,) * 2, mode="bilinear", align_corners=False
            )
        features = self.convs(images).flatten(1)  # (B, 16 · width)
        return self.tokens(features).view(len(images), TOKENS, self.width)


def fit_loss(tokens: Float[Tensor, "B T D"], target: Float[Tensor, "B T D"]) -> Tensor:
    """How far reference tokens are from the text encoder's tokens of their scenes' captions
    (mean squared error; the target is not trained by it)."""
    return (tokens - target.detach()).square().mean()


def as_prompt_tokens(
    text: Float[Tensor, "B L D"], reference: Float[Tensor, "B T D"] | None
) -> Float[Tensor, "B L2 D"]:
    """The tokens a denoiser attends to: the prompt's, then the reference's (where a row has no
    reference, a row of zeros, the prompt's again: attention and mean over a sequence repeated
    are those over the sequence, to rounding, so that row is read as without a reference; where
    no row has one, the prompt's tokens alone, exactly)."""
    if reference is None:
        return text
    reference = reference.to(text.dtype)
    shown = reference.abs().flatten(1).amax(1) > 0
    if not torch.onnx.is_in_onnx_export() and not bool(shown.any()):
        return text  # (an ONNX graph, of fixed shapes, takes every row through one path)
    return torch.cat([text, torch.where(shown[:, None, None], reference, text)], 1)

"""Reference images as guidance: a style image for every view, or content images by direction.

The paper's style-guided synthesis gives the prior a reference image beside the text and
balances the two with an extended classifier-free guidance (m3d.priors.sds.guided_residual);
its content transfer gives each view the reference of the direction it looks from (front,
side, back, overhead). `References` holds what a run scores with: the images' tokens, encoded
once by an image-conditioned prior, and picks each view's row.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from m3d.errors import InputError

DIRECTIONS: Mapping[str, tuple[tuple[float, float], ...]] = {
    "front": ((0.0, 0.0),),
    "side": ((0.0, 90.0), (0.0, -90.0)),
    "back": ((0.0, 180.0),),
    "overhead": ((90.0, 0.0),),
}
"""(elevation, azimuth) in degrees of each labelled direction (the side is either side)."""
PAPER_SCALE = 100.0
"""The guidance scale the paper's (w_text, w_joint) add up to."""


@dataclass(frozen=True)
class References:
    """What a run's views are scored with: one style row, or one row per labelled direction."""

    tokens: Tensor
    """(R, T, D): `encode_references` of the style image, or of each labelled image."""
    labels: tuple[str, ...]
    """The direction of each row ("style" for a style image)."""

    @classmethod
    def encode(cls, prior, images: Mapping[str, Float[Tensor, "1 3 H W"]]) -> "References":
        """Encode `images` (label: image in [0, 1]; "style" alone, or directions of
        DIRECTIONS) with `prior`, once; a prior without image conditioning is an InputError."""
        if not prior.image_conditioned:
            raise InputError(
                "--style/--reference: this prior has no image conditioning; use a builtin prior "
                "trained with references or Stable Diffusion with an IP-Adapter "
                "(diffusers:PATH#ip-adapter=DIR)"
            )
        if not images or ("style" in images and len(images) > 1):
            raise ValueError("References.encode: a style image alone, or labelled directions")
        unknown = sorted(set(images) - {"style", *DIRECTIONS})
        if unknown:
            raise ValueError(f"References.encode: unknown direction {unknown[0]!r}")
        labels = tuple(images)
        with torch.no_grad():
            tokens = prior.encode_references(torch.cat([images[k] for k in labels]))
        return cls(tokens.detach(), labels)

    def for_views(self, cameras) -> Tensor:
        """Each camera's row: the style's, or the labelled direction nearest to where the camera
        looks from (the smallest angle between the two directions from the object)."""
        if self.labels == ("style",):
            return self.tokens.expand(len(cameras), -1, -1)
        views = _unit(cameras.elevation, cameras.azimuth)  # (B, 3)
        best = []
        for label in self.labels:
            points = torch.tensor(DIRECTIONS[label])
            directions = _unit(points[:, 0], points[:, 1]).to(views)  # (K, 3)
            best.append((views @ directions.T).amax(1))  # cosine of the nearest of the label's
        index = torch.stack(best, 1).argmax(1)
        return self.tokens[index.to(self.tokens.device)]


def scaled_weights(weights: tuple[float, float], guidance_scale: float) -> tuple[float, float]:
    """The paper's (w_text, w_joint), whose sum is its guidance of 100, in a prior's own units:
    each times guidance_scale / 100 (50, 50 at a prior's guidance 5: 2.5, 2.5)."""
    factor = guidance_scale / PAPER_SCALE
    return weights[0] * factor, weights[1] * factor


def _unit(elevation: Tensor, azimuth: Tensor) -> Tensor:
    e, a = elevation * (math.pi / 180), azimuth * (math.pi / 180)
    return torch.stack([e.cos() * a.cos(), e.cos() * a.sin(), e.sin()], -1)

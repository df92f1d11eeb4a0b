"""Colours and patterns of the builtin world, as functions of the 3D surface point.

Patterns are defined in the object's canonical frame, so they look the same from every view.
Their period is 0.06 world units: 2.7 to 6.9 pixels at 128² for the paper's cameras (distance
1.5 to 2, focal 0.7 to 1.35), 0.7 to 1.7 pixels at 32². Renders filter them like a mip-mapped
texture (`pattern_visibility`): at fewer than 1.5 pixels per period a pattern is its average
colour, from 3 pixels on it is fully drawn. So patterns are visible at 128² and not at 32².
"""

import math

import torch
from jaxtyping import Bool, Float
from torch import Tensor

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "green": (0.10, 0.62, 0.16),
    "blue": (0.10, 0.25, 0.85),
    "yellow": (0.95, 0.85, 0.10),
    "orange": (0.95, 0.50, 0.05),
    "purple": (0.55, 0.15, 0.70),
    "white": (0.95, 0.95, 0.95),
    "black": (0.06, 0.06, 0.06),
    "pink": (0.98, 0.55, 0.72),
    "brown": (0.50, 0.30, 0.12),
}  # sRGB, in [0, 1]
PATTERNS = ("plain", "stripes", "dots", "checks")


def rgb(color: str) -> tuple[float, float, float]:
    """The sRGB value of a world colour word, or of a colour written `#rrggbb` (a scene outside
    the world's palette, such as a subject to personalize a prior on)."""
    if color in COLORS:
        return COLORS[color]
    if len(color) == 7 and color[0] == "#":
        try:
            return tuple(int(color[i : i + 2], 16) / 255 for i in (1, 3, 5))  # type: ignore[return-value]
        except ValueError:
            pass
    raise ValueError(f"unknown colour {color!r}: a world colour word or #rrggbb")


PERIOD = 0.06  # world units
DOT_RADIUS = 0.3  # of the period
COVERAGE = {"plain": 0.0, "stripes": 0.5, "checks": 0.5, "dots": 4 / 3 * math.pi * DOT_RADIUS**3}


def pattern_mask(pattern: str, points: Float[Tensor, "N 3"]) -> Bool[Tensor, " N"]:
    """Where the pattern colour shows at these canonical points."""
    if pattern == "plain":
        return torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    if pattern == "stripes":  # horizontal bands, half the period each
        return torch.frac(points[:, 2] / PERIOD + 1000.0) < 0.5
    if pattern == "checks":  # a 3D checkerboard of cells half a period wide
        cells = torch.floor(points / (PERIOD / 2)).long().sum(-1)
        return cells % 2 == 0
    if pattern == "dots":  # balls around the points of a lattice one period apart
        nearest = torch.round(points / PERIOD) * PERIOD
        return (points - nearest).norm(dim=-1) < DOT_RADIUS * PERIOD
    raise ValueError(f"unknown pattern {pattern!r}")


def pattern_visibility(pixels_per_period: Tensor) -> Tensor:
    """How much of a pattern's contrast survives at this sampling rate, in [0, 1]."""
    return ((pixels_per_period - 1.5) / 1.5).clamp(0, 1)

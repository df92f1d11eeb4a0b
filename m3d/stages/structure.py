"""The structure term of an edit: the edited field's occupancy held to its input's.

Occupancy here is o(x) = 1 − 2^(−σ(x) / level) of a density σ, where `level` is the automatic
surface level of the field's ray-marching step (m3d.geometry.isosurface): 0 where the field is
empty, ½ on its surface, near 1 inside. At the start of an edit the input field's occupancy is
taken at the centres of a `CELLS`³ grid over its bounding cube (the `Anchor`); each iteration
draws `SAMPLES` points, half uniformly in the cube (so that the edit neither fills its bound
nor grows floaters) and half in the box that holds the input's object, and the term is the mean
of (o_edited − o_input)² there, the input's occupancy read trilinearly from the grid. A shape
edit moves the surface where the prompt pulls harder than `structure_weight` holds; a colour
edit keeps it. A resumable edit keeps its anchor (`edit.anchor`, docs/checkpoint-format.md).

The weight an edit leaves open follows from its two prompts (`default_weight`): an edit whose
words differ from its base's only in appearance words (`APPEARANCE`: colours, shades,
patterns, materials, finishes) holds its structure hard; any other may change the shape.
"""

import re
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from m3d.geometry.isosurface import auto_threshold
from m3d.world.appearance import COLORS, PATTERNS

_LOOKS = """
    grey gray silver gold golden beige cyan magenta teal turquoise navy maroon crimson scarlet
    violet lavender lilac indigo olive lime tan cream ivory amber coral peach light dark bright
    pale deep pastel neon colored coloured colorful colourful multicolored striped stripe dotted
    dot spotted spots polka checked checkered chequered check plaid tartan floral flowery
    patterned pattern zigzag wooden wood metal metallic steel iron copper bronze brass chrome
    aluminium aluminum glass marble stone plastic rubber ceramic porcelain clay concrete leather
    fabric velvet shiny glossy matte rusty painted polished transparent translucent
"""
APPEARANCE = frozenset((*COLORS, *PATTERNS, *_LOOKS.split()))
"""Words that name how an object looks, not its shape."""
NEUTRAL = frozenset(("a", "an", "the", "and", "with", "of", "in", "made", "its", "their"))
"""Words an appearance edit may add or drop ("a cube with white stripes")."""

CELLS = 128
"""Cells per side of an anchor's grid."""
SAMPLES = 8192
"""Points an iteration's structure term is measured at."""


def occupancy(density: Tensor, level: float) -> Tensor:
    """1 − 2^(−σ / level): ½ at the surface level."""
    return -torch.expm1(-density * (torch.log(torch.tensor(2.0)) / level))


@dataclass(frozen=True)
class Anchor:
    """An input field's occupancy on a grid over [−radius, radius]³ (indexed x, y, z), the box
    that holds its object, and the level the occupancy is measured at."""

    grid: Float[Tensor, "A A A"]
    radius: float
    level: float
    low: Float[Tensor, " 3"]
    high: Float[Tensor, " 3"]

    @classmethod
    @torch.no_grad()
    def of(cls, geometry, volume, cells: int = CELLS) -> "Anchor":
        """The anchor of a field's geometry with its coarse config `volume`."""
        device = next(geometry.parameters()).device
        r, level = volume.bound_radius, auto_threshold(volume.samples_per_ray)
        axis = (torch.arange(cells, device=device) + 0.5) / cells * 2 * r - r
        points = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        density = torch.cat([geometry.density(p) for p in points.split(2**17)])
        grid = occupancy(density, level).view(cells, cells, cells)
        return cls.from_grid(grid.half().cpu(), r, level)

    @classmethod
    def from_grid(cls, grid: Tensor, radius: float, level: float) -> "Anchor":
        """An anchor of a saved grid; its box is where the occupancy passes ½, padded by two
        cells (the whole cube for an empty grid)."""
        cells = grid.shape[0]
        inside = (grid.float() > 0.5).nonzero()
        if len(inside) == 0:
            low, high = torch.full((3,), -radius), torch.full((3,), radius)
        else:
            size = 2 * radius / cells
            low = (inside.min(0).values - 2) * size - radius
            high = (inside.max(0).values + 3) * size - radius
        return cls(grid, radius, level, low.clamp(-radius, radius), high.clamp(-radius, radius))

    def at(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, " N"]:
        """The anchored occupancy at points (trilinear; 0 outside the cube)."""
        grid = self.grid.to(points.device, torch.float32)[None, None]
        where = (points / self.radius).flip(-1).view(1, 1, 1, -1, 3)  # grid_sample is z, y, x
        return F.grid_sample(grid, where, align_corners=False).view(-1)


def structure_loss(geometry, anchor: Anchor, generator: torch.Generator, count: int = SAMPLES):
    """Mean of (o_edited − o_anchored)² at `count` points: half in the cube, half in the
    anchor's box."""
    device = next(geometry.parameters()).device
    half = count // 2
    cube = (torch.rand(half, 3, generator=generator) * 2 - 1) * anchor.radius
    box = anchor.low + torch.rand(count - half, 3, generator=generator) * (anchor.high - anchor.low)
    points = torch.cat([cube, box]).to(device)
    edited = occupancy(geometry.density(points), anchor.level)
    return (edited - anchor.at(points)).square().mean()


def appearance_only(base_prompt: str, prompt: str) -> bool:
    """Whether `prompt` changes the words of `base_prompt`, and only in appearance words (and
    the words that join them): a colour, pattern or material edit."""
    changed = set(_words(base_prompt)) ^ set(_words(prompt))
    return bool(changed) and changed <= APPEARANCE | NEUTRAL


def default_weight(cfg, base_prompt: str, prompt: str):
    """The edit config `cfg` with its structure weight filled in where it leaves it open: its
    appearance weight for an appearance-only edit of `base_prompt`, else its shape weight."""
    if cfg.structure_weight is not None:
        return cfg
    kept = appearance_only(base_prompt, prompt)
    weight = cfg.appearance_structure_weight if kept else cfg.shape_structure_weight
    return replace(cfg, structure_weight=weight)


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())

"""The surface of a density field: where it crosses a threshold, on a tight tetrahedral grid.

A first pass over the whole bounding cube at a low resolution finds the box that holds the
density above the threshold; the second pass extracts the surface on a grid fitted to that box
(padded by two cells), so the resolution is spent on the object.

The automatic threshold is threestudio's known-good iso-level for Magic3D's coarse density, 10
at 1024 samples per ray, scaled to the step the field was trained with (`auto_threshold`): a
field rendered with an 8 times longer step only needs an 8 times lower density to look as
opaque, so the iso-level keeps the per-sample opacity of the known-good one (1 − exp(−10 δ) with
δ = 4/1024: 0.038). A field whose density never reaches it, or exceeds it everywhere, falls
back to half its peak density, and a field with no density at all is an error that suggests
--threshold.
"""

import logging
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from m3d.errors import InputError
from m3d.geometry.marching_tets import marching_tets
from m3d.geometry.mesh import Mesh
from m3d.geometry.tetgrid import tet_grid

log = logging.getLogger("m3d")
AUTO_THRESHOLD = 10.0  # at PAPER_SAMPLES samples per ray
PAPER_SAMPLES = 1024


def auto_threshold(samples_per_ray: int) -> float:
    """The known-good iso-level 10, scaled to the ray-marching step of `samples_per_ray`."""
    return AUTO_THRESHOLD * samples_per_ray / PAPER_SAMPLES


@dataclass(frozen=True)
class Isosurface:
    surface: Mesh
    threshold: float
    box: tuple[Tensor, Tensor]  # low and high corners of the grid used


@torch.no_grad()
def _densities(density: Callable[[Tensor], Tensor], points: Tensor, chunk: int = 2**17) -> Tensor:
    return torch.cat([density(p).float().cpu() for p in points.split(chunk)])


def density_isosurface(
    density: Callable[[Tensor], Tensor],
    radius: float,
    threshold: float | str = "auto",
    resolution: int = 64,
    scout: int = 32,
    auto_level: float = AUTO_THRESHOLD,
) -> Isosurface:
    """The surface `density = threshold` of a field inside the cube [−radius, radius]³;
    `threshold="auto"` tries `auto_level` first (see `auto_threshold`)."""
    level, low, high = tight_box(density, radius, threshold, scout, auto_level)
    fine = tet_grid(resolution)
    positions = low + (fine.vertices + 1) / 2 * (high - low)
    values = _densities(density, positions)
    surface = marching_tets(positions, level - values, fine.tets)  # negative inside
    if len(surface.faces) == 0:
        raise InputError(
            f"the field gives no surface at density {level:g}; pass --threshold with a lower value"
        )
    return Isosurface(surface, level, (low, high))


def tight_box(
    density: Callable[[Tensor], Tensor],
    radius: float,
    threshold: float | str = "auto",
    scout: int = 32,
    auto_level: float = AUTO_THRESHOLD,
) -> tuple[float, Tensor, Tensor]:
    """The iso-level and the box (low and high corners) that holds the density above it,
    found on a `scout`-cell grid over [−radius, radius]³ and padded by two of its cells."""
    grid = tet_grid(scout)
    values = _densities(density, grid.vertices * radius)
    level = _choose(values, threshold, auto_level)
    points = grid.vertices[values > level] * radius
    cell = 2 * radius / scout
    low = (points.min(0).values - 2 * cell).clamp_min(-radius)
    high = (points.max(0).values + 2 * cell).clamp_max(radius)
    return level, low, high


def _choose(values: Tensor, threshold: float | str, auto_level: float) -> float:
    peak, floor = float(values.max()), float(values.min())
    if threshold != "auto":
        level = float(threshold)
        if not floor < level < peak:
            raise InputError(
                f"--threshold {level:g}: the field's density spans {floor:.3g} to {peak:.3g}, "
                "so that level gives an empty or all-full mesh; choose a value inside it or auto"
            )
        return level
    if floor < auto_level < peak:
        return auto_level
    if peak <= 1e-3:
        raise InputError(
            f"the field is empty (peak density {peak:.3g}); nothing to extract. Train it longer, "
            "or pass --threshold"
        )
    level = floor + 0.5 * (peak - floor)
    log.warning(
        "density never crosses %g (range %.3g to %.3g); using %.3g (pass --threshold to choose)",
        auto_level,
        floor,
        peak,
        level,
    )
    return level

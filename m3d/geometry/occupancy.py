"""The coarse stage's occupancy grid: which cells of the bounding cube may hold density.

As in instant-NGP: every cell starts at a high density (so nothing is skipped at first), and
every few iterations each cell's value becomes max(decay · old, density at a random point of the
cell). Ray samples in cells below the threshold min(mean density, 0.01 / step) are skipped
before the field is evaluated: 0.01 / step is the density whose sample would have opacity
about 0.01.
"""

import torch
from jaxtyping import Bool, Float
from torch import Tensor


class OccupancyGrid:
    def __init__(self, resolution: int, radius: float, init: float, decay: float) -> None:
        self.resolution, self.radius, self.decay = resolution, radius, decay
        self.density = torch.full((resolution,) * 3, float(init))

    def cells(self, points: Float[Tensor, "N 3"]) -> Tensor:
        """Flat cell index of each point (points outside the cube are clamped to its border)."""
        r = self.resolution
        ijk = ((points / self.radius + 1) / 2 * r).long().clamp(0, r - 1)
        return (ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]

    def occupied(self, points: Float[Tensor, "N 3"], step: float) -> Bool[Tensor, " N"]:
        threshold = min(float(self.density.mean()), 0.01 / step)
        flat = self.density.view(-1).to(points.device)
        return flat[self.cells(points)] > threshold

    @torch.no_grad()
    def update(self, density_fn, generator: torch.Generator, chunk: int = 2**16) -> None:
        """Decay, then take the density at one random point per cell where it is higher."""
        r = self.resolution
        grid = torch.stack(torch.meshgrid(*[torch.arange(r)] * 3, indexing="ij"), -1).view(-1, 3)
        jitter = torch.rand(grid.shape, generator=generator)
        points = ((grid + jitter) / r * 2 - 1) * self.radius
        sampled = torch.cat([density_fn(p) for p in points.split(chunk)]).cpu()
        self.density = torch.maximum(self.density * self.decay, sampled.view(r, r, r))

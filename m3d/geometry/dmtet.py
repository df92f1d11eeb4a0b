"""DMTet: a deformable tetrahedral grid with a signed distance per vertex (Magic3D §4.2).

The grid (m3d.geometry.tetgrid) is fitted to a box; each vertex carries an SDF value (negative
inside) and a deformation parameter d, which moves it by half a cell times tanh(d) along each
axis (the known-good (1/res)·tanh(offset) of a [−1, 1]³ grid), so neighbouring vertices never
swap places. The surface is the SDF's zero level set through differentiable marching
tetrahedra: gradients of anything computed from it reach both the SDF and the deformation.
"""

import torch
from jaxtyping import Float
from torch import Tensor, nn

from m3d.geometry.marching_tets import marching_tets
from m3d.geometry.mesh import Mesh
from m3d.geometry.tetgrid import crossing_tets, tet_grid


class DMTet(nn.Module):
    """SDF and deformation on a `resolution`³-cell grid over the box [low, high]."""

    def __init__(
        self, resolution: int, low: Float[Tensor, " 3"], high: Float[Tensor, " 3"]
    ) -> None:
        super().__init__()
        grid = tet_grid(resolution)
        self.resolution = resolution
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).clone())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).clone())
        self.register_buffer("unit", grid.vertices.clone(), persistent=False)  # in [−1, 1]³
        self.register_buffer("tets", grid.tets.clone(), persistent=False)
        self.sdf = nn.Parameter(torch.zeros(len(grid.vertices)))
        self.deformation = nn.Parameter(torch.zeros(len(grid.vertices), 3))

    @property
    def rest_positions(self) -> Float[Tensor, "N 3"]:
        """Grid vertices before deformation, in world units."""
        return self.low + (self.unit + 1) / 2 * (self.high - self.low)

    def positions(self) -> Float[Tensor, "N 3"]:
        """Deformed grid vertices: at most half a cell from their rest positions."""
        half_cell = (self.high - self.low) / (2 * self.resolution)
        return self.rest_positions + half_cell * torch.tanh(self.deformation)

    def surface(self) -> Mesh:
        """The SDF's zero level set on the deformed grid (only cells it crosses are visited)."""
        candidates = crossing_tets(self.resolution, self.sdf.detach() < 0)
        return marching_tets(self.positions(), self.sdf, self.tets[candidates])

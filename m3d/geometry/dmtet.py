"""DMTet: a deformable tetrahedral grid with a signed distance per vertex (Magic3D §4.2).

The grid (m3d.geometry.tetgrid) is fitted to a box; each vertex carries an SDF value (negative
inside) and a deformation parameter d, which moves it by half a cell times tanh(d) along each
axis (the known-good (1/res)·tanh(offset) of a [−1, 1]³ grid), so neighbouring vertices never
swap places. The surface is the SDF's zero level set through differentiable marching
tetrahedra: gradients of anything computed from it reach both the SDF and the deformation.

`distance_sdf` turns any SDF into a signed distance to its own surface (in world units), so
that a learning rate moves the surface by about that distance a step wherever it starts.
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


SAMPLES_PER_EDGE = 6
"""Distances are measured to points that divide each face's edges in this many parts: a point
of the surface is at most a sixth of a face's edge (a cell at most) from the nearest one."""
BAND = 3
"""Cells from the surface within which the SDF is the distance; further out it is ±BAND cells
(a narrow band, as level-set methods keep: the search stays fast on a surface of any size)."""


@torch.no_grad()
def distance_sdf(dmtet: DMTet) -> Float[Tensor, " N"]:
    """Each grid vertex's distance to the SDF's surface, with the SDF's sign (negative inside;
    a zero stays zero), clamped at BAND cells. Interpolated along a grid edge, it crosses zero
    where the surface does to within the sampling (exactly where the surface is flat), so the
    surface is kept while values away from it, which a density field leaves at a clamp, become
    distances."""
    from scipy.spatial import cKDTree  # a k-d tree of the surface's points

    surface = dmtet.surface()
    if len(surface.faces) == 0:
        return dmtet.sdf.detach().clone()
    k = SAMPLES_PER_EDGE
    weights = [(a / k, b / k, 1 - (a + b) / k) for a in range(k + 1) for b in range(k + 1 - a)]
    weights = torch.tensor(weights, dtype=surface.vertices.dtype, device=surface.vertices.device)
    points = torch.einsum("sj,fjc->fsc", weights, surface.vertices[surface.faces])
    # the sliding-midpoint tree: ten times faster to query than the balanced one on the grid's
    # lattice-aligned points
    tree = cKDTree(points.reshape(-1, 3).cpu().double().numpy(), balanced_tree=False)
    band = BAND * float((dmtet.high - dmtet.low).max()) / dmtet.resolution
    distance, _ = tree.query(dmtet.positions().cpu().double().numpy(), distance_upper_bound=band)
    distance = torch.from_numpy(distance).clamp_max(band).to(dmtet.sdf)
    return torch.sign(dmtet.sdf.detach()) * distance

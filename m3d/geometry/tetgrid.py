"""A tetrahedral grid of the cube [−s, s]³ at any resolution, generated, never downloaded.

The cube is divided into N³ cells and each cell into the six tetrahedra of its Kuhn
(Freudenthal) split, all sharing the cell's diagonal from its (0, 0, 0) to its (1, 1, 1) corner.
The same split in every cell makes the grid conforming: neighbouring cells agree on the two
triangles of every shared face, so a surface extracted from it is closed. Grids are cached per
resolution.
"""

from dataclasses import dataclass
from functools import cache

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor

# Corners of a cell by bits (x = 1, y = 2, z = 4); each tet walks from corner 0 to corner 7
# along one permutation of the axes.
KUHN = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))


@dataclass(frozen=True)
class TetGrid:
    vertices: Float[Tensor, "V 3"]  # in [−1, 1]³; scale to the box you need
    tets: Int[Tensor, "T 4"]
    resolution: int


@cache
def tet_grid(resolution: int) -> TetGrid:
    """(resolution + 1)³ vertices and 6 · resolution³ tetrahedra."""
    n = resolution
    axis = torch.linspace(-1.0, 1.0, n + 1)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    i, j, k = torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij")
    base = ((i * (n + 1) + j) * (n + 1) + k).reshape(-1)
    corner = torch.tensor(
        [((c & 1) * (n + 1) + ((c >> 1) & 1)) * (n + 1) + ((c >> 2) & 1) for c in range(8)]
    )
    # Corner bits are (x, y, z) = (i, j, k) steps; vertex index is (i (n+1) + j)(n+1) + k.
    corners = base[:, None] + corner[None]  # (cells, 8)
    tets = corners[:, torch.tensor(KUHN)].reshape(-1, 4)
    return TetGrid(grid, tets, n)


def crossing_tets(resolution: int, inside: Bool[Tensor, " V"]) -> Int[Tensor, " T"]:
    """Indices (ascending) of the tetrahedra of `tet_grid(resolution)` in cells whose eight
    corners are not all inside or all outside: the only ones marching tetrahedra can cut.
    Found with 2×2×2 pooling over the vertex grid, so a surface that crosses few cells costs
    a pass over the vertices rather than over all tetrahedra."""
    n = resolution
    volume = inside.view(1, 1, n + 1, n + 1, n + 1).to(
        torch.float16 if inside.is_cuda else torch.float32
    )
    any_inside = F.max_pool3d(volume, 2, stride=1)
    all_inside = -F.max_pool3d(-volume, 2, stride=1)
    cells = torch.nonzero((any_inside != all_inside).reshape(-1)).squeeze(1)
    return (cells[:, None] * len(KUHN) + torch.arange(len(KUHN), device=cells.device)).reshape(-1)

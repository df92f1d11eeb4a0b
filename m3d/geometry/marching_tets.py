"""Differentiable marching tetrahedra: the zero level set of an SDF on a tetrahedral grid.

Negative SDF is inside. Every tetrahedron edge whose ends have opposite signs gets one surface
vertex, at the zero of the SDF interpolated linearly along the edge, so vertex positions are
differentiable in both the SDF values and the (deformed) grid positions. A tetrahedron with one
vertex apart from the others gives a triangle, one with two and two a quad (two triangles).
Each triangle is oriented afterwards so that its normal points from the inside end of one of its
edges to the outside end (judged on the edges' midpoints): the surface is consistently oriented,
outward.
"""

import torch
from jaxtyping import Float, Int
from torch import Tensor

from m3d.geometry.mesh import Mesh

EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
# Triangles (as tet-edge numbers) for each inside-bit pattern of the four vertices; -1: none.
_ONE = {0: (0, 1, 2), 1: (0, 3, 4), 2: (1, 3, 5), 3: (2, 4, 5)}
_TWO = {
    (0, 1): ((1, 2, 4), (1, 4, 3)),
    (0, 2): ((0, 2, 5), (0, 5, 3)),
    (0, 3): ((0, 1, 5), (0, 5, 4)),
}


def _table() -> Tensor:
    table = torch.full((16, 2, 3), -1, dtype=torch.long)
    for case in range(1, 15):
        inside = [v for v in range(4) if case >> v & 1]
        if len(inside) in (1, 3):
            lone = inside[0] if len(inside) == 1 else ({0, 1, 2, 3} - set(inside)).pop()
            table[case, 0] = torch.tensor(_ONE[lone])
        else:
            pair = tuple(inside) if 0 in inside else tuple(sorted({0, 1, 2, 3} - set(inside)))
            table[case] = torch.tensor(_TWO[pair])
    return table


TABLE = _table()


def marching_tets(
    positions: Float[Tensor, "N 3"], sdf: Float[Tensor, " N"], tets: Int[Tensor, "T 4"]
) -> Mesh:
    """The surface where `sdf` (per grid vertex, negative inside) crosses zero; its `edges` are
    the grid edge each surface vertex lies on."""
    # A value of exactly zero counts as just outside, so no surface vertex sits on a grid vertex
    # (several edges would put coincident vertices there and tear the mesh).
    sdf = torch.where(sdf == 0, torch.full_like(sdf, 1e-12), sdf)
    inside = sdf < 0
    corner_inside = inside.to(torch.uint8)[tets]  # (T, 4)
    bits = corner_inside[:, 0] | corner_inside[:, 1] << 1 | corner_inside[:, 2] << 2
    bits = bits | corner_inside[:, 3] << 3
    active = torch.nonzero((bits > 0) & (bits < 15)).squeeze(1)
    tets, bits = tets[active], bits[active].long()
    # 1. Surface vertices: one per grid edge with a sign change, shared between tetrahedra.
    pairs = tets[:, torch.tensor(EDGES, device=sdf.device)]  # (T, 6, 2)
    pairs = torch.sort(pairs, dim=-1).values
    keys = pairs[..., 0] * positions.shape[0] + pairs[..., 1]
    crossing = inside[pairs[..., 0]] != inside[pairs[..., 1]]
    unique, inverse = torch.unique(keys[crossing], return_inverse=True)
    edge_vertex = torch.full(keys.shape, -1, dtype=torch.long, device=sdf.device)
    edge_vertex[crossing] = inverse
    a, b = unique // positions.shape[0], unique % positions.shape[0]
    sa, sb = sdf[a][:, None], sdf[b][:, None]
    vertices = (positions[a] * sb - positions[b] * sa) / (sb - sa)
    # 2. Triangles from the table, then outward orientation.
    table = TABLE.to(sdf.device)[bits]  # (T, 2, 3) tet-edge numbers
    valid = table[..., 0] >= 0
    tet_of = torch.arange(len(tets), device=sdf.device)[:, None].expand(-1, 2)[valid]
    local = table[valid]  # (F, 3)
    faces = torch.gather(edge_vertex[tet_of], 1, local)
    first = pairs[tet_of, local[:, 0]]  # (F, 2): the grid edge of each face's first vertex
    inner = torch.where(inside[first[:, 0]], first[:, 0], first[:, 1])
    outer = torch.where(inside[first[:, 0]], first[:, 1], first[:, 0])
    # Orientation from the grid edges' midpoints, which never coincide (interpolated vertices
    # can, where the SDF is nearly zero at a grid vertex), and lie on the same edges.
    midpoints = (positions.detach()[a] + positions.detach()[b]) / 2
    p = midpoints[faces]
    normal = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = (normal * (positions.detach()[outer] - positions.detach()[inner])).sum(-1) < 0
    faces = torch.where(flip[:, None], faces[:, [0, 2, 1]], faces)
    return Mesh(vertices, faces, edges=torch.stack([a, b], -1))

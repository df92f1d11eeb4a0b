"""Voxelization of closed meshes by signed ray crossings, robust to overlapping parts.

For every column of voxel centres, the vertical line is intersected with all triangles; going up,
a face whose outward normal points down enters a solid (+1), one pointing up leaves it (-1). The
running sum is the winding number, so a voxel is inside where it is positive: overlapping closed
parts (an object's union of primitives) count once, without any boolean operation.
"""

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

# Column positions are nudged off the grid by an irrational fraction of a voxel, so that lines
# through symmetric meshes do not pass exactly through their edges and vertices.
_NUDGE = (0.000123 * 2**0.5, 0.000123 * 3**0.5)


def occupancy(
    vertices: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    resolution: int = 64,
    bound: float = 1.0,
) -> Bool[Tensor, "R R R"]:
    """Which voxel centres of the cube [-bound, bound]^3 (indexed x, y, z) lie inside the mesh."""
    step = 2 * bound / resolution
    tri = vertices.double()[faces.long()]  # (F, 3, 3)
    x, y, z = tri.unbind(-1)
    # 1. Candidate columns in each triangle's xy bounding box.
    first_x = torch.ceil((x.amin(1) + bound) / step - 0.5 - _NUDGE[0]).clamp_min(0).long()
    last_x = (
        torch.floor((x.amax(1) + bound) / step - 0.5 - _NUDGE[0]).clamp_max(resolution - 1).long()
    )
    first_y = torch.ceil((y.amin(1) + bound) / step - 0.5 - _NUDGE[1]).clamp_min(0).long()
    last_y = (
        torch.floor((y.amax(1) + bound) / step - 0.5 - _NUDGE[1]).clamp_max(resolution - 1).long()
    )
    size_x, size_y = (last_x - first_x + 1).clamp_min(0), (last_y - first_y + 1).clamp_min(0)
    count = size_x * size_y
    owner = torch.repeat_interleave(torch.arange(len(count)), count)
    local = torch.arange(len(owner)) - (torch.cumsum(count, 0) - count)[owner]
    ix = first_x[owner] + local % size_x[owner]
    iy = first_y[owner] + local // size_x[owner]
    px = -bound + (ix + 0.5 + _NUDGE[0]) * step
    py = -bound + (iy + 0.5 + _NUDGE[1]) * step
    # 2. Barycentrics of the column in the triangle's xy projection; keep the hits.
    ax, ay, bx, by, cx, cy = (
        x[owner, 0],
        y[owner, 0],
        x[owner, 1],
        y[owner, 1],
        x[owner, 2],
        y[owner, 2],
    )
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    w1 = ((px - ax) * (cy - ay) - (py - ay) * (cx - ax)) / area
    w2 = ((bx - ax) * (py - ay) - (by - ay) * (px - ax)) / area
    hit = (area != 0) & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    owner, ix, iy, w1, w2, area = owner[hit], ix[hit], iy[hit], w1[hit], w2[hit], area[hit]
    height = z[owner, 0] + w1 * (z[owner, 1] - z[owner, 0]) + w2 * (z[owner, 2] - z[owner, 0])
    # 3. Signed crossings: area > 0 means the outward normal points up, so going up leaves.
    enters = torch.where(area > 0, -1, 1)
    above = torch.ceil((height + bound) / step - 0.5).clamp(0, resolution).long()
    counts = torch.zeros(resolution, resolution, resolution + 1, dtype=torch.long)
    counts.index_put_((ix, iy, above), enters, accumulate=True)
    return torch.cumsum(counts, -1)[..., :resolution] > 0


def winding_number(
    points: Float[Tensor, "N 3"],
    vertices: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    budget: int = 2**22,
) -> Float[Tensor, " N"]:
    """Generalized winding number of each point (1 inside a closed part, 0 outside; overlaps add).

    The sum of the solid angles of all triangles seen from the point, over 4 pi (van Oosterom and
    Strackee's formula).
    """
    tri = vertices.double()[faces.long()]  # (F, 3, 3)
    chunk = max(1, budget // max(1, len(faces)))  # points x faces per step stays bounded
    out = []
    for start in range(0, len(points), chunk):
        d = tri[None] - points[start : start + chunk].double()[:, None, None, :]  # (n, F, 3, 3)
        a, b, c = d.unbind(2)
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        numerator = (a * torch.linalg.cross(b, c)).sum(-1)
        denominator = (
            la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        )
        out.append(2 * torch.atan2(numerator, denominator).sum(-1) / (4 * torch.pi))
    return torch.cat(out).float() if out else points.new_zeros(0)

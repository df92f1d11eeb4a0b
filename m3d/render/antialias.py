"""Analytic silhouette antialiasing (after nvdiffrast), whose gradient moves the silhouette.

For every pair of horizontally or vertically adjacent pixels that see different triangles, take
the nearer triangle T and follow the segment from its pixel centre to the other across the
mesh until it leaves through a silhouette edge (a mesh boundary, or an edge shared with a
triangle facing the other way on screen). If it does, the edge crosses the segment at a
fraction t of the way: when t > 1/2 the far
pixel is covered by T over t - 1/2 of its width, when t < 1/2 T's own pixel is uncovered over
1/2 - t, and the colours are blended by those fractions. t depends on the edge's screen
positions, hence on the vertices, which is how image losses reach silhouettes.
"""

import torch
from jaxtyping import Float, Int
from torch import Tensor


def edge_topology(faces: Int[Tensor, "F 3"]) -> Int[Tensor, "F 3"]:
    """For each face and each edge (opposite vertex k), the face across it; -1 if none.

    Edges shared by more than two faces count as boundaries. Compute once per mesh topology and
    pass to `antialias` when rendering the same faces many times.
    """
    f = faces.long()
    count = f.shape[0]
    start, end = f[:, [1, 2, 0]].reshape(-1), f[:, [2, 0, 1]].reshape(-1)
    low, high = torch.minimum(start, end), torch.maximum(start, end)
    key = low * (int(f.max()) + 1 if count else 1) + high
    order = torch.argsort(key)
    sorted_key = key[order]
    neighbour = torch.full((3 * count,), -1, dtype=torch.long, device=f.device)
    if count < 2:
        return neighbour.view(count, 3)
    pair = sorted_key[1:] == sorted_key[:-1]  # i and i+1 share an edge
    before = torch.cat([pair.new_zeros(1), pair[:-1]])
    after = torch.cat([pair[1:], pair.new_zeros(1)])
    manifold = torch.nonzero(pair & ~before & ~after).squeeze(1)
    first, second = order[manifold], order[manifold + 1]
    neighbour[first], neighbour[second] = second // 3, first // 3
    return neighbour.view(count, 3)


def antialias(
    color: Float[Tensor, "B H W C"],
    rast,  # Rasterization
    clip_pos: Float[Tensor, "*batch V 4"],
    faces: Int[Tensor, "F 3"],
    topology: Int[Tensor, "F 3"] | None = None,
) -> Float[Tensor, "B H W C"]:
    """Blend colours across silhouette edges by their analytic pixel coverage."""
    clip = clip_pos if clip_pos.dim() == 3 else clip_pos[None]
    topology = edge_topology(faces) if topology is None else topology
    batch, height, width = rast.triangle_id.shape
    f = faces.long()
    # 1. Screen positions (x right, y down, in pixels) and the facing of every triangle.
    w = clip[..., 3]
    screen = torch.stack(
        [(clip[..., 0] / w + 1) * (width / 2), (1 - clip[..., 1] / w) * (height / 2)], -1
    )
    corners = screen[:, f]  # (Bc, F, 3, 2)
    with torch.no_grad():
        area = _cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])
        facing = torch.sign(area) * (w[:, f] > 0).all(-1)
    flat_color = color.reshape(batch * height * width, -1)
    deltas = torch.zeros_like(flat_color)
    # 2. Horizontal then vertical neighbours.
    pixel = torch.arange(batch * height * width, device=color.device).view(batch, height, width)
    for p, q in ((pixel[:, :, :-1], pixel[:, :, 1:]), (pixel[:, :-1, :], pixel[:, 1:, :])):
        in_pix, out_pix, alpha = _crossings(
            p.reshape(-1), q.reshape(-1), rast, corners, facing, topology, height, width
        )
        if in_pix.numel():
            c_in, c_out = flat_color[in_pix], flat_color[out_pix]
            grow, shrink = (alpha - 0.5).clamp_min(0)[:, None], (0.5 - alpha).clamp_min(0)[:, None]
            deltas = deltas.index_add(0, out_pix, grow * (c_in - c_out))
            deltas = deltas.index_add(0, in_pix, shrink * (c_out - c_in))
    return (flat_color + deltas).view_as(color)


def _crossings(p, q, rast, corners, facing, topology, height: int, width: int, walk: int = 4):
    """Silhouette crossings between pixel pairs (p, q): T's pixel, the other, and t (with grad).

    From T, the segment between the centres is followed across at most `walk` edges shared with
    same-facing triangles (thin triangles along a silhouette) until it leaves through a silhouette.
    """
    tri, depth = rast.triangle_id.reshape(-1), rast.depth.reshape(-1).detach()
    differ = tri[p] != tri[q]
    p, q = p[differ], q[differ]
    p_in = depth[p] <= depth[q]
    in_pix, out_pix = torch.where(p_in, p, q), torch.where(p_in, q, p)
    image = in_pix // (height * width)
    image = image if corners.shape[0] > 1 else torch.zeros_like(image)
    centre_in, centre_out = _centre(in_pix, height, width), _centre(out_pix, height, width)
    with torch.no_grad():
        owner = tri[in_pix]
        sign = facing[image, owner]
        found = torch.zeros_like(owner, dtype=torch.bool)
        going = sign != 0
        edge = torch.zeros_like(owner)
        for _ in range(walk):
            v = corners[image, owner]
            e_in, e_out = _edges(v, centre_in, sign), _edges(v, centre_out, sign)
            leaving = e_out < e_in
            t = torch.where(
                leaving, e_in / (e_in - e_out).clamp_min(1e-12), torch.full_like(e_in, 2.0)
            )
            t_exit, k = t.min(dim=1)
            going &= t_exit < 1
            across = topology[owner, k]
            across_facing = torch.where(across >= 0, facing[image, across.clamp_min(0)], -sign)
            silhouette = going & (across_facing != sign)
            found |= silhouette
            edge = torch.where(silhouette, k, edge)
            going &= ~silhouette
            owner = torch.where(going, across, owner)
    index = torch.nonzero(found).squeeze(1)
    if index.numel() == 0:
        empty = in_pix[:0]
        return empty, empty, corners.new_zeros(0)
    v = corners[image[index], owner[index]]  # differentiable
    k, s = edge[index], sign[index]
    a_in = _edge_at(v, k, centre_in[index], s)
    a_out = _edge_at(v, k, centre_out[index], s)
    return in_pix[index], out_pix[index], a_in / (a_in - a_out)


def _centre(pixel: Tensor, height: int, width: int) -> Tensor:
    local = pixel % (height * width)
    return torch.stack([local % width, local // width], -1).to(torch.get_default_dtype()) + 0.5


def _cross(u: Tensor, v: Tensor) -> Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _edges(vertices: Tensor, point: Tensor, sign: Tensor) -> Tensor:
    """Edge functions of the three edges (opposite vertex k) at `point`, positive inside."""
    return torch.stack(
        [_edge_at(vertices, torch.full_like(sign, k).long(), point, sign) for k in range(3)], -1
    )


def _edge_at(vertices: Tensor, k: Tensor, point: Tensor, sign: Tensor) -> Tensor:
    rows = torch.arange(vertices.shape[0], device=vertices.device)
    start, end = vertices[rows, (k + 1) % 3], vertices[rows, (k + 2) % 3]
    return sign * _cross(end - start, point.to(vertices.dtype) - start)

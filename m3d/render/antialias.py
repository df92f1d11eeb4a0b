"""Analytic silhouette antialiasing (after nvdiffrast), whose gradient moves the silhouette.

For every pair of horizontally or vertically adjacent pixels that see different triangles, take
the nearer triangle T and follow the segment from its pixel centre to the other across the
mesh until it leaves through a silhouette edge (a mesh boundary, or an edge shared with a
triangle facing the other way on screen). If it does, the edge crosses the segment at a
fraction t of the way: when t > 1/2 the far pixel is covered by T over t - 1/2 of its width,
when t < 1/2 T's own pixel is uncovered over 1/2 - t, and the colours are blended by those
fractions. t depends on the edge's screen positions, hence on the vertices, which is how image
losses reach silhouettes.
"""

import torch
from jaxtyping import Float, Int
from torch import Tensor

from m3d.geometry.mesh_ops import edge_topology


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
    # 1. Screen positions (x right, y down, in pixels), differentiable.
    w = clip[..., 3]
    screen = torch.stack(
        [(clip[..., 0] / w + 1) * (width / 2), (1 - clip[..., 1] / w) * (height / 2)], -1
    )
    with torch.no_grad():
        edges, facing = _edge_table(screen, w, faces)
    flat_color = color.reshape(batch * height * width, -1)
    deltas = torch.zeros_like(flat_color)
    # 2. Horizontal then vertical neighbours.
    pixel = torch.arange(batch * height * width, device=color.device).view(batch, height, width)
    for p, q in ((pixel[:, :, :-1], pixel[:, :, 1:]), (pixel[:, :-1, :], pixel[:, 1:, :])):
        found = _crossings(
            p.reshape(-1), q.reshape(-1), rast, edges, facing, topology, clip.shape[0]
        )
        if found is None:
            continue
        in_pix, out_pix, face, edge, sign = found
        alpha = _crossing_fraction(screen, faces, face, edge, sign, in_pix, out_pix, height, width)
        c_in, c_out = flat_color[in_pix], flat_color[out_pix]
        grow, shrink = (alpha - 0.5).clamp_min(0)[:, None], (0.5 - alpha).clamp_min(0)[:, None]
        deltas = deltas.index_add(0, out_pix, grow * (c_in - c_out))
        deltas = deltas.index_add(0, in_pix, shrink * (c_out - c_in))
    return (flat_color + deltas).view_as(color)


def _edge_table(screen: Tensor, w: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    """Per (image, face): edge functions as (a, b, c) rows, a*x + b*y + c > 0 inside; facing.

    Returns ``edges`` (Bc*F, 3, 3) and ``facing`` (Bc*F,) in {-1, 0, 1}; 0 marks triangles that
    are degenerate or reach behind the camera, which never start a silhouette.
    """
    f = faces.long()
    x, y = screen[..., 0][:, f], screen[..., 1][:, f]  # (Bc, F, 3)
    area = (x[..., 1] - x[..., 0]) * (y[..., 2] - y[..., 0]) - (y[..., 1] - y[..., 0]) * (
        x[..., 2] - x[..., 0]
    )
    facing = (torch.sign(area) * (w[:, f] > 0).all(-1)).reshape(-1)
    start, end = [1, 2, 0], [2, 0, 1]
    dx, dy = x[..., end] - x[..., start], y[..., end] - y[..., start]
    a, b = -dy, dx
    c = dy * x[..., start] - dx * y[..., start]
    edges = torch.stack([a, b, c], -1).reshape(-1, 3, 3) * facing[:, None, None]
    return edges, facing


def _crossings(p, q, rast, edges, facing, topology, clip_batch: int, walk: int = 4):
    """The pixel pairs whose segment leaves the nearer triangle through a silhouette edge.

    From T, the segment between the centres is followed across at most `walk` edges shared with
    same-facing triangles (thin triangles along a silhouette). Returns T's pixel, the other
    pixel, the face and edge crossed and that face's facing, or None.
    """
    faces_count = topology.shape[0]
    tri, depth = rast.triangle_id.reshape(-1), rast.depth.reshape(-1).detach()
    height, width = rast.triangle_id.shape[1:]
    with torch.no_grad():
        # 1. Pairs that see different triangles, T's pixel first.
        tp, tq = tri[p], tri[q]
        differ = torch.nonzero(tp != tq).squeeze(1)
        p, q, tp, tq = p[differ], q[differ], tp[differ], tq[differ]
        p_in = depth[p] <= depth[q]
        in_pix, out_pix = torch.where(p_in, p, q), torch.where(p_in, q, p)
        owner, other = torch.where(p_in, tp, tq), torch.where(p_in, tq, tp)
        image = in_pix // (height * width) if clip_batch > 1 else torch.zeros_like(in_pix)
        base = image * faces_count
        sign = facing[base + owner]
        # 2. Neighbours across an edge, facing the same way, share a surface: no silhouette.
        same_surface = (
            (topology[owner] == other[:, None]).any(1)
            & (other >= 0)
            & (facing[base + other.clamp_min(0)] == sign)
        )
        active = torch.nonzero((sign != 0) & ~same_surface).squeeze(1)
        cin, cout = _centre(in_pix[active], height, width), _centre(out_pix[active], height, width)
        current = owner[active]
        hits, hit_edges, hit_faces = [], [], []
        # 3. Walk across same-facing neighbours until a silhouette edge (or the other pixel).
        for _ in range(walk):
            e = edges[base[active] + current]  # (N, 3, 3)
            e_in = e[..., 0] * cin[:, :1] + e[..., 1] * cin[:, 1:] + e[..., 2]
            e_out = e[..., 0] * cout[:, :1] + e[..., 1] * cout[:, 1:] + e[..., 2]
            t = torch.where(
                e_out < e_in, e_in / (e_in - e_out).clamp_min(1e-12), torch.full_like(e_in, 2.0)
            )
            t_exit, k = t.min(dim=1)
            across = topology[current, k]
            across_facing = torch.where(
                across >= 0, facing[base[active] + across.clamp_min(0)], -sign[active]
            )
            silhouette = (t_exit < 1) & (across_facing != sign[active])
            hit = torch.nonzero(silhouette).squeeze(1)
            hits.append(active[hit]), hit_edges.append(k[hit]), hit_faces.append(current[hit])
            going = torch.nonzero((t_exit < 1) & ~silhouette).squeeze(1)
            active, current, cin, cout = active[going], across[going], cin[going], cout[going]
            if active.numel() == 0:
                break
        index = torch.cat(hits)
        if index.numel() == 0:
            return None
        return (
            in_pix[index],
            out_pix[index],
            torch.cat(hit_faces),
            torch.cat(hit_edges),
            sign[index],
        )


def _crossing_fraction(screen, faces, face, edge, sign, in_pix, out_pix, height: int, width: int):
    """t for each crossing, differentiable with respect to the screen positions of the edge."""
    image = in_pix // (height * width) if screen.shape[0] > 1 else torch.zeros_like(in_pix)
    corners = faces.long()[face]  # (N, 3)
    start = torch.gather(corners, 1, ((edge + 1) % 3)[:, None]).squeeze(1)
    end = torch.gather(corners, 1, ((edge + 2) % 3)[:, None]).squeeze(1)
    a, b = screen[image, start], screen[image, end]  # (N, 2)
    cin, cout = (
        _centre(in_pix, height, width).to(a.dtype),
        _centre(out_pix, height, width).to(a.dtype),
    )

    def edge_function(point):
        d = b - a
        return sign * (d[:, 0] * (point[:, 1] - a[:, 1]) - d[:, 1] * (point[:, 0] - a[:, 0]))

    e_in, e_out = edge_function(cin), edge_function(cout)
    return e_in / (e_in - e_out)


def _centre(pixel: Tensor, height: int, width: int) -> Tensor:
    local = pixel % (height * width)
    return torch.stack([local % width, local // width], -1).to(torch.get_default_dtype()) + 0.5

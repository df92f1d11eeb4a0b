"""Which triangle each pixel sees: the non-differentiable half of rasterization.

Triangles are clipped against the near plane in clip space, projected and snapped to a grid of
1/256 pixel. Edge functions are then evaluated exactly (integers held in float64, which is exact
below 2^53 and vectorizes where int64 multiplication does not) at pixel centres, with a top-left
fill rule, so a pixel centre on an edge shared by two triangles is covered exactly once. Depth is
resolved with one `scatter_reduce(amin)` over 64-bit keys (depth bits, triangle id).

Triangles are binned by the power-of-two size of their bounding box, and each bin is evaluated
as one dense broadcast (box rows x box columns x triangles), in chunks of at most `budget`
candidates, which bounds memory. Small triangles use float32, where their values are exact.
"""

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

SUBPIXEL = 256  # fixed-point steps per pixel
GUARD = 2**16  # screen coordinates are clamped to +-GUARD pixels, keeping edge functions < 2^53
EMPTY = torch.iinfo(torch.int64).max
# A triangle spanning at most 8 pixels each way has edge functions below 2 * (8 * SUBPIXEL)^2
# = 2^23 over its bounding box: exact in float32, which halves the work of testing its pixels.
SMALL_BOX = 8


def visible_triangles(
    clip_pos: Float[Tensor, "B V 4"],
    faces: Int[Tensor, "F 3"],
    height: int,
    width: int,
    budget: int = 1 << 20,
) -> Int[Tensor, "B H W"]:
    """The id of the nearest triangle at each pixel centre (-1: none), over a batch of images."""
    with torch.no_grad():
        batch, count, device = clip_pos.shape[0], clip_pos.shape[1], clip_pos.device
        clip, f = clip_pos.detach().double(), faces.long()
        corners = (torch.arange(batch, device=device)[:, None, None] * count + f).reshape(-1, 3)
        # 1. Triangles wholly in front of the near plane use their vertices' projections...
        behind = (clip[..., 2] + clip[..., 3] < 0).reshape(-1)
        crossing = behind[corners].any(1)
        front = torch.nonzero(~crossing).squeeze(1)
        projected = torch.stack(_project(*clip.reshape(-1, 4).unbind(-1), height, width), -1)
        per_corner = [projected.index_select(0, corners[front, k]) for k in range(3)]
        xs, ys, ds = ([c[:, n] for c in per_corner] for n in range(3))
        origin = front
        # 2. ... the few that cross it are clipped in clip space first.
        if bool(crossing.any()):
            across = torch.nonzero(crossing).squeeze(1)
            pieces, source = _clip_near(clip.reshape(-1, 4)[corners[across]])
            extra = [_project(*pieces[:, k].unbind(-1), height, width) for k in range(3)]
            xs, ys, ds = (
                [torch.cat([old[k], extra[k][n]]) for k in range(3)]
                for n, old in enumerate((xs, ys, ds))
            )
            origin = torch.cat([front, across[source]])
        # 3. Small triangles are set up and tested in float32 (exact for them), others in float64.
        keys = torch.full((batch * height * width,), EMPTY, dtype=torch.int64, device=device)
        limit = SMALL_BOX * SUBPIXEL
        small = (_highest(xs) - _lowest(xs) <= limit) & (_highest(ys) - _lowest(ys) <= limit)
        for group, dtype in ((small, torch.float32), (~small, torch.float64)):
            index = torch.nonzero(group).squeeze(1)
            if index.numel() == 0:
                continue
            pick = [[v.index_select(0, index).to(dtype) for v in values] for values in (xs, ys, ds)]
            source = origin.index_select(0, index)
            setup, bins = _setup(*pick, source, faces.shape[0], height, width)
            # 4. Depth-test the pixels of every bounding box, bin by bin, in bounded chunks.
            for begin, end, box in bins:
                step = max(1, budget // (box[0] * box[1]))
                for start in range(begin, end, step):
                    _splat(keys, setup.slice(start, min(start + step, end)), box, height, width)
        result = torch.where(keys != EMPTY, keys & 0xFFFFFFFF, torch.full_like(keys, -1))
        return result.view(batch, height, width)


def _lowest(v: list[Tensor]) -> Tensor:
    return torch.minimum(torch.minimum(v[0], v[1]), v[2])


def _highest(v: list[Tensor]) -> Tensor:
    return torch.maximum(torch.maximum(v[0], v[1]), v[2])


def _project(x: Tensor, y: Tensor, z: Tensor, w: Tensor, height: int, width: int):
    """Fixed-point screen x (right) and y (down), and NDC depth, of points with w > 0."""
    inverse_w = 1.0 / w.clamp_min(1e-12)
    sx = torch.round(((x * inverse_w + 1.0) * (width / 2)).clamp(-GUARD, GUARD) * SUBPIXEL)
    sy = torch.round(((1.0 - y * inverse_w) * (height / 2)).clamp(-GUARD, GUARD) * SUBPIXEL)
    return sx, sy, z * inverse_w


@dataclass(frozen=True)
class _Setup:
    """Per screen triangle, what the pixel tests need, in bounding-box-local pixel coordinates.

    At pixel (first_x + lx, first_y + ly), edge k's function with the top-left bias folded in is
    ``edges[k] * lx + edges[3 + k] * ly + edges[6 + k]``, positive inside; the NDC depth is
    ``plane . (lx, ly, 1)``. `ints` holds first_x, first_y, image and triangle id; `size` the box
    width and height. `edges` has triangles along its rows, so that pixel tests broadcast along
    long contiguous rows; the others have a row per triangle, to be gathered per pixel. `edges`
    is float32 for small triangles (exact there), else float64. Triangles are sorted by bin.
    """

    edges: Float[Tensor, "9 N"]
    plane: Float[Tensor, "N 3"]
    ints: Int[Tensor, "N 4"]
    size: Int[Tensor, "N 2"]

    def slice(self, begin: int, end: int) -> "_Setup":
        rows = slice(begin, end)
        return _Setup(self.edges[:, rows], self.plane[rows], self.ints[rows], self.size[rows])


def _clip_near(tri: Float[Tensor, "N 3 4"]) -> tuple[Float[Tensor, "M 3 4"], Int[Tensor, " M"]]:
    """Clip triangles to the half-space in front of the near plane (z > -w), in clip space.

    Returns the pieces and, for each, the index of the triangle it came from. A triangle with one
    vertex behind becomes a quad (two triangles), with two behind a smaller triangle; one
    entirely behind is dropped. New vertices lie on the original edges.
    """
    distance = tri[..., 2] + tri[..., 3]  # >= 0 in front of the near plane
    behind = distance < 0
    count = behind.sum(dim=1)
    index = torch.arange(tri.shape[0], device=tri.device)
    if not bool(count.any()):
        return tri, index
    keep = count == 0
    pieces, origins = [tri[keep]], [index[keep]]
    for n_behind in (1, 2):
        select = count == n_behind
        if not select.any():
            continue
        t, d, b = tri[select], distance[select], behind[select]
        # Rotate vertices so that the odd one out (behind if one, in front if two) comes first.
        odd = torch.argmax((b if n_behind == 1 else ~b).int(), dim=1)
        order = (odd[:, None] + torch.arange(3, device=t.device)) % 3
        t = torch.gather(t, 1, order[..., None].expand(-1, -1, 4))
        d = torch.gather(d, 1, order)
        a, v1, v2 = t[:, 0], t[:, 1], t[:, 2]
        p1 = a + (d[:, 0] / (d[:, 0] - d[:, 1]))[:, None] * (v1 - a)  # on edge a-v1, at d = 0
        p2 = a + (d[:, 0] / (d[:, 0] - d[:, 2]))[:, None] * (v2 - a)  # on edge a-v2, at d = 0
        if n_behind == 1:
            new = [torch.stack([p1, v1, v2], 1), torch.stack([p1, v2, p2], 1)]
        else:
            new = [torch.stack([a, p1, p2], 1)]
        pieces += new
        origins += [index[select]] * len(new)
    return torch.cat(pieces), torch.cat(origins)


def _setup(
    xs: list, ys: list, ds: list, origin: Tensor, faces: int, height: int, width: int
) -> tuple[_Setup, list[tuple[int, int, tuple[int, int]]]]:
    """Bound, sort by bin, orient and describe the projected triangles.

    Returns the setup of the triangles with an area and a non-empty box, sorted by bin, and the
    bins as (begin, end, (box rows, box columns)), boxes rounded up to powers of two. Works on
    one contiguous vector per vertex and coordinate: on a CPU, tensors with a trailing dimension
    of 3 make every operation slow.
    """
    # 1. The pixel centres in the bounding box, clipped to the image.
    half = SUBPIXEL // 2
    first_x = torch.ceil((_lowest(xs) - half) / SUBPIXEL).clamp_min(0)
    first_y = torch.ceil((_lowest(ys) - half) / SUBPIXEL).clamp_min(0)
    size_x = torch.floor((_highest(xs) - half) / SUBPIXEL).clamp_max(width - 1) - first_x + 1
    size_y = torch.floor((_highest(ys) - half) / SUBPIXEL).clamp_max(height - 1) - first_y + 1
    area = (xs[1] - xs[0]) * (ys[2] - ys[0]) - (ys[1] - ys[0]) * (xs[2] - xs[0])
    # 2. Keep triangles with an area and a box, sorted by bin: gathering vectors is cheap here.
    present = torch.nonzero((area != 0) & (size_x > 0) & (size_y > 0)).squeeze(1)
    box_x = torch.exp2(torch.ceil(torch.log2(size_x.index_select(0, present)))).long()
    box_y = torch.exp2(torch.ceil(torch.log2(size_y.index_select(0, present)))).long()
    key, permutation = (box_y * (1 << 20) + box_x).sort()
    order = present.index_select(0, permutation)

    def pick(v: Tensor) -> Tensor:
        return v.index_select(0, order)

    xs, ys, ds = [pick(v) for v in xs], [pick(v) for v in ys], [pick(v) for v in ds]
    first_x, first_y, size_x, size_y = map(pick, (first_x, first_y, size_x, size_y))
    area, origin = pick(area), pick(origin)
    # 3. Counter-clockwise on screen (positive area): swap vertices 1 and 2 where it is not.
    flip = area < 0
    for v in (xs, ys, ds):
        v[1], v[2] = torch.where(flip, v[2], v[1]), torch.where(flip, v[1], v[2])
    area = area.abs()
    # 4. Edge k runs from vertex k+1 to k+2; its function is affine in the box-local pixel.
    origin_x, origin_y = first_x * SUBPIXEL + half, first_y * SUBPIXEL + half  # the first centre
    step_x, step_y, offset, plane = [], [], [], [0.0, 0.0, 0.0]
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        dx, dy = xs[j] - xs[i], ys[j] - ys[i]
        edge = (-dy * SUBPIXEL, dx * SUBPIXEL, dx * (origin_y - ys[i]) - dy * (origin_x - xs[i]))
        for n in range(3):
            plane[n] = plane[n] + ds[k] * edge[n]
        # Of an edge's two directions exactly one is "top-left": shared edges are drawn once.
        top_left = (dy < 0) | ((dy == 0) & (dx > 0))
        step_x.append(edge[0]), step_y.append(edge[1]), offset.append(edge[2] + top_left)
    setup = _Setup(
        edges=torch.stack([*step_x, *step_y, *offset]),
        plane=torch.stack(plane, 1) / area[:, None],
        ints=torch.stack([first_x.long(), first_y.long(), origin // faces, origin % faces], 1),
        size=torch.stack([size_x, size_y], 1).long(),
    )
    values, counts = torch.unique_consecutive(key, return_counts=True)
    ends = torch.cumsum(counts, 0).tolist()
    bins = [
        (end - n, end, (v >> 20, v & ((1 << 20) - 1)))
        for v, n, end in zip(values.tolist(), counts.tolist(), ends, strict=True)
    ]
    return setup, bins


def _splat(
    keys: Int[Tensor, " P"], setup: _Setup, box: tuple[int, int], height: int, width: int
) -> None:
    """Depth-test every pixel of these triangles' boxes (all of shape `box`) into `keys`."""
    # 1. Exact edge functions over the whole box at once: (rows, columns, triangles), triangles
    # innermost so that every operation runs along long contiguous rows.
    rows, cols = box
    dtype = setup.edges.dtype
    ly = torch.arange(rows, dtype=dtype, device=keys.device)[:, None, None]
    lx = torch.arange(cols, dtype=dtype, device=keys.device)[None, :, None]
    edges, size = setup.edges[:, None, None, :], setup.size.T[:, None, None, :]
    inside = (lx < size[0]) & (ly < size[1])
    for k in range(3):  # per edge: a (1, cols, T) and a (rows, 1, T) term, one full-size add
        inside &= (edges[k] * lx) + (edges[3 + k] * ly + edges[6 + k]) > 0
    y, x, t = torch.nonzero(inside, as_tuple=True)
    # 2. Depth (NDC z is affine on screen), kept inside [-1, 1].
    plane = setup.plane.index_select(0, t)
    z = (plane[:, 0] * x + plane[:, 1] * y + plane[:, 2]).float()
    in_range = torch.nonzero((z >= -1) & (z <= 1)).squeeze(1)
    t, x, y, z = t[in_range], x[in_range], y[in_range], z[in_range]
    # 3. One min-reduction over (depth bits, triangle id) keys per pixel.
    where = setup.ints.index_select(0, t)
    pixel = (where[:, 2] * height + where[:, 1] + y) * width + where[:, 0] + x
    depth_bits = ((z + 1) * 0.5).clamp(0, 1).abs().view(torch.int32).long()  # abs: -0.0 -> +0.0
    keys.scatter_reduce_(0, pixel, (depth_bits << 32) | where[:, 3], reduce="amin")

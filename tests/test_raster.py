"""The rasterizer against exact answers, a ray-casting reference and finite differences."""

import pytest
import torch

from m3d.render.cameras import orbit_cameras
from m3d.render.coverage import visible_triangles
from m3d.render.raster import antialias, edge_topology, interpolate, rasterize, rasterize_uv


def ndc(points_px, height, width, z=0.0, w=1.0):
    """Clip coordinates of points given in pixels (x right, y down), w = 1 unless given."""
    p = torch.as_tensor(points_px, dtype=torch.float64)
    x = p[:, 0] / width * 2 - 1
    y = 1 - p[:, 1] / height * 2
    zs = torch.full_like(x, z) if not torch.is_tensor(z) else z
    return torch.stack([x * w, y * w, zs * w, torch.full_like(x, w)], -1)


def inside_reference(points_px, height, width):
    """Pixel centres strictly inside a triangle (float64 edge functions, no ties expected)."""
    v = torch.as_tensor(points_px, dtype=torch.float64)
    rows, cols = torch.meshgrid(
        torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij"
    )
    p = torch.stack([cols, rows], -1).double()

    def edge(a, b):
        return (b[0] - a[0]) * (p[..., 1] - a[1]) - (b[1] - a[1]) * (p[..., 0] - a[0])

    e = torch.stack([edge(v[1], v[2]), edge(v[2], v[0]), edge(v[0], v[1])])
    return (e > 0).all(0) | (e < 0).all(0)


def test_single_triangle_covers_exactly_the_pixel_centres_inside():
    height, width = 13, 17
    points = [(1.3, 2.2), (15.7, 4.1), (6.2, 11.9)]
    rast = rasterize(ndc(points, height, width).float(), torch.tensor([[0, 1, 2]]), (height, width))
    expected = inside_reference(points, height, width)
    assert expected.sum() > 40
    assert torch.equal(rast.mask[0], expected)
    assert (rast.triangle_id[0][expected] == 0).all() and (
        rast.triangle_id[0][~expected] == -1
    ).all()
    assert torch.isinf(rast.depth[0][~expected]).all()


def test_winding_does_not_matter():
    height, width = 9, 9
    clip = ndc([(1.1, 1.2), (8.3, 2.2), (3.4, 7.7)], height, width).float()
    a = rasterize(clip, torch.tensor([[0, 1, 2]]), (height, width))
    b = rasterize(clip, torch.tensor([[0, 2, 1]]), (height, width))
    assert torch.equal(a.triangle_id, b.triangle_id) and a.mask.sum() > 10


def test_overlapping_triangles_respect_depth_in_any_order():
    height, width = 16, 16
    far_px = [(1.2, 1.3), (14.7, 1.9), (2.1, 14.6)]
    near_px = [(14.6, 14.2), (2.3, 6.1), (13.9, 2.2)]
    clip = torch.cat(
        [ndc(far_px, height, width, z=0.4), ndc(near_px, height, width, z=-0.2)]
    ).float()
    both = inside_reference(far_px, height, width) & inside_reference(near_px, height, width)
    assert both.sum() > 10
    for faces, near_id in (
        (torch.tensor([[0, 1, 2], [3, 4, 5]]), 1),
        (torch.tensor([[3, 4, 5], [0, 1, 2]]), 0),
    ):
        rast = rasterize(clip, faces, (height, width))
        assert (rast.triangle_id[0][both] == near_id).all()
        assert torch.allclose(rast.depth[0][both], torch.tensor(-0.2))


def _coverage_counts(clip, faces, height, width):
    """How many triangles cover each pixel, rendering them one at a time."""
    counts = torch.zeros(height, width, dtype=torch.long)
    for face in faces:
        counts += rasterize(clip, face[None], (height, width)).mask[0].long()
    return counts


def test_quad_covers_every_interior_pixel_exactly_once():
    # The diagonal passes exactly through pixel centres (x + y = 10 at centres (i + 0.5, 9.5 - i)).
    height, width = 12, 12
    clip = ndc([(1.0, 1.0), (11.0, 1.0), (11.0, 11.0), (1.0, 11.0)], height, width).float()
    faces = torch.tensor([[0, 1, 3], [1, 2, 3]])
    counts = _coverage_counts(clip, faces, height, width)
    interior = torch.zeros(height, width, dtype=torch.bool)
    interior[1:11, 1:11] = True
    assert torch.equal(counts, interior.long())
    assert torch.equal(rasterize(clip, faces, (height, width)).mask[0], interior)


def test_fan_and_grid_meshes_have_no_cracks_and_no_double_cover():
    # A grid whose vertices sit on pixel centres and edges, plus a fan around a pixel centre.
    height, width = 24, 24
    g = torch.Generator().manual_seed(0)
    n = 5
    xs = torch.linspace(2, 22, n)
    grid = torch.stack(torch.meshgrid(xs, xs, indexing="xy"), -1).reshape(-1, 2)
    jitter = (torch.randint(0, 3, grid.shape, generator=g) * 0.5 - 0.5) * (grid > 2) * (grid < 22)
    vertices = grid + jitter
    quads = [
        (r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c)
        for r in range(n - 1)
        for c in range(n - 1)
    ]
    faces = torch.tensor([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    clip = ndc(vertices.tolist(), height, width).float()
    counts = _coverage_counts(clip, faces, height, width)
    rows, cols = torch.meshgrid(
        torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij"
    )
    hull = (cols > 2) & (cols < 22) & (rows > 2) & (rows < 22)
    assert (counts[hull] == 1).all() and (counts[~hull] <= 1).all()
    centre = torch.tensor([[12.5, 12.5]])
    ring = torch.stack(
        [
            12.5 + 6 * torch.cos(torch.arange(8) * torch.pi / 4),
            12.5 + 6 * torch.sin(torch.arange(8) * torch.pi / 4),
        ],
        -1,
    )
    fan_clip = ndc(torch.cat([centre, ring]).tolist(), height, width).float()
    fan = torch.tensor([[0, 1 + k, 1 + (k + 1) % 8] for k in range(8)])
    fan_counts = _coverage_counts(fan_clip, fan, height, width)
    assert fan_counts[12, 12] == 1 and fan_counts.max() == 1 and fan_counts.sum() > 80


def _triangle_scene():
    cams = orbit_cameras(1, elevation=25.0, distance=2.0, focal=0.9)
    cams = type(cams)(
        cams.elevation, cams.azimuth + 20.0, cams.distance, cams.focal, cams.light_position
    )
    positions = torch.tensor(
        [[0.3, -0.6, -0.4], [-0.5, 0.7, -0.2], [0.1, 0.2, 0.8]], dtype=torch.float64
    )
    return cams, positions


def _clip(cams, positions, size):
    homogeneous = torch.cat([positions, torch.ones(len(positions), 1, dtype=positions.dtype)], -1)
    return homogeneous @ cams.mvp(size, size)[0].to(positions.dtype).T


def _ray_hits(cams, positions, size):
    """Reference: Moller-Trumbore intersection of each pixel's ray with the triangle."""
    rays = cams.rays(size, size)
    o, d = rays.origins[0].double(), rays.directions[0].double()
    v0, v1, v2 = positions
    e1, e2 = v1 - v0, v2 - v0
    p = torch.linalg.cross(d, e2.expand_as(d))
    det = (p * e1).sum(-1)
    s = o - v0
    u = (s * p).sum(-1) / det
    qv = torch.linalg.cross(s, e1.expand_as(s))
    v = (d * qv).sum(-1) / det
    t = (qv * e2).sum(-1) / det
    hit = (u > 0) & (v > 0) & (u + v < 1) & (t > 0)
    return hit, torch.stack([1 - u - v, u, v], -1), o + t[..., None] * d


def test_perspective_correct_interpolation_matches_ray_casting():
    size = 48
    cams, positions = _triangle_scene()
    clip = _clip(cams, positions, size)
    rast = rasterize(clip.float(), torch.tensor([[0, 1, 2]]), (size, size))
    hit, bary, points = _ray_hits(cams, positions, size)
    assert hit.sum() > 200
    mismatch = rast.mask[0] ^ hit
    assert mismatch.sum() <= 0.01 * hit.sum()  # only centres within rounding of an edge may differ
    both = rast.mask[0] & hit
    assert torch.allclose(rast.barycentric[0][both].double(), bary[both], atol=1e-4)
    located = interpolate(positions[None].float(), rast, torch.tensor([[0, 1, 2]]))[0]
    assert torch.allclose(located[both].double(), points[both], atol=1e-4)


def test_mesh_partly_behind_the_camera_renders_only_its_visible_part():
    size = 40
    cams = orbit_cameras(1, elevation=10.0, distance=1.0, focal=0.8)
    # A large triangle on the ground plane z = -0.3 that reaches far behind the camera.
    positions = torch.tensor(
        [[-6.0, -4.0, -0.3], [6.0, -4.0, -0.3], [0.0, 6.0, -0.3]], dtype=torch.float64
    )
    clip = _clip(cams, positions, size)
    assert (clip[:, 3] < 0).any() and (clip[:, 3] > 0).any()
    faces = torch.tensor([[0, 1, 2]])
    rast = rasterize(clip.float(), faces, (size, size))
    hit, bary, points = _ray_hits(cams, positions, size)
    distance = (points - cams.position[0].double()).norm(dim=-1)
    beyond = distance > 100.0 * 0.95  # the far plane cuts the plane near the horizon
    visible = hit & ~beyond
    assert visible.sum() > 300 and (~hit).sum() > 100
    mismatch = (rast.mask[0] ^ visible) & ~(hit & (distance > 50))
    assert mismatch.sum() <= 0.01 * visible.sum()
    both = rast.mask[0] & visible & (distance < 20)
    assert torch.isfinite(rast.barycentric).all() and torch.isfinite(rast.depth[rast.mask]).all()
    assert torch.allclose(rast.barycentric[0][both].double(), bary[both], atol=1e-4)


def test_triangles_behind_the_camera_draw_nothing():
    clip = torch.tensor([[-0.5, -0.5, 0.0, -1.0], [0.5, -0.5, 0.0, -1.0], [0.0, 0.5, 0.0, -1.0]])
    rast = rasterize(clip, torch.tensor([[0, 1, 2]]), (8, 8))
    assert not rast.mask.any()


def test_batches_match_single_images_and_chunking_changes_nothing():
    size = 32
    cams = orbit_cameras(3, elevation=30.0, distance=2.0)
    g = torch.Generator().manual_seed(1)
    positions = torch.rand(60, 3, generator=g) - 0.5
    faces = torch.randint(0, 60, (80, 3), generator=g)
    homogeneous = torch.cat([positions, torch.ones(60, 1)], -1)
    clip = torch.einsum("bij,vj->bvi", cams.mvp(size, size), homogeneous)
    batch = rasterize(clip, faces, (size, size))
    for b in range(3):
        single = rasterize(clip[b], faces, (size, size))
        assert torch.equal(batch.triangle_id[b], single.triangle_id[0])
        assert torch.allclose(batch.barycentric[b], single.barycentric[0])
    tiny = visible_triangles(clip, faces, size, size, budget=7)
    assert torch.equal(tiny, batch.triangle_id) and batch.mask.sum() > 500


def _generic_scene():
    """Two triangles in perspective (w != 1), with no pixel centre near an edge at 12 x 10."""
    clip = torch.tensor(
        [
            [-0.81, -0.72, 0.10, 1.10],
            [0.77, -0.63, 0.20, 1.30],
            [0.05, 0.83, 0.15, 0.90],
            [0.91, 0.74, 0.30, 1.20],
        ],
        dtype=torch.float64,
    )
    return clip, torch.tensor([[0, 1, 2], [1, 3, 2]]), (10, 12)


def test_interpolate_gradients_match_finite_differences():
    clip, faces, resolution = _generic_scene()
    attr = torch.rand(1, 4, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))

    def render(attr, clip):
        return interpolate(attr, rasterize(clip, faces, resolution), faces)

    assert rasterize(clip, faces, resolution).mask.sum() > 40
    assert torch.autograd.gradcheck(
        render, (attr.requires_grad_(), clip.clone().requires_grad_()), eps=1e-6, atol=1e-5
    )


def test_antialias_gradient_moves_the_silhouette():
    torch.manual_seed(0)
    height, width = 8, 8
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    right = torch.tensor(
        0.5 + 0.3 * 2 / width, dtype=torch.float64, requires_grad=True
    )  # edge at x = 6.3 px

    def render(right):
        one, zero, half = (torch.tensor(v, dtype=torch.float64) for v in (1.0, 0.0, 0.5))
        clip = torch.stack(
            [
                torch.stack([-half, -half, zero, one]),
                torch.stack([right, -half, zero, one]),
                torch.stack([right, half, zero, one]),
                torch.stack([-half, half, zero, one]),
            ]
        )
        rast = rasterize(clip, faces, (height, width))
        color = interpolate(torch.ones(1, 4, 1, dtype=torch.float64), rast, faces)
        return antialias(color, rast, clip, faces)

    image = render(right)
    assert torch.allclose(image[0, 2:6, 6, 0], torch.full((4,), 0.3, dtype=torch.float64))
    assert torch.allclose(image[0, 2:6, 2:6, 0], torch.ones(4, 4, dtype=torch.float64))
    (gradient,) = torch.autograd.grad(render(right).sum(), right)
    # Moving the right edge by one clip unit (W/2 pixels) uncovers W/2 pixel widths per row, 4 rows.
    assert gradient.item() == pytest.approx(4 * width / 2, rel=1e-6)
    step = 1e-4
    numeric = (render(right + step).sum() - render(right - step).sum()) / (2 * step)
    assert numeric.item() == pytest.approx(gradient.item(), rel=1e-6)


def test_antialias_gradcheck_for_vertex_positions_in_perspective():
    clip, faces, resolution = _generic_scene()
    colours = torch.rand(1, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

    def render(clip):
        rast = rasterize(clip, faces, resolution)
        return antialias(interpolate(colours, rast, faces), rast, clip, faces)

    plain = interpolate(colours, rasterize(clip, faces, resolution), faces)
    assert not torch.allclose(render(clip), plain), "silhouette pixels are blended"
    assert torch.autograd.gradcheck(render, (clip.clone().requires_grad_(),), eps=1e-6, atol=1e-5)


def test_antialias_leaves_interior_edges_alone():
    clip, faces, resolution = _generic_scene()
    rast = rasterize(clip, faces, resolution)
    color = interpolate(torch.ones(1, 4, 1, dtype=torch.float64), rast, faces)
    out = antialias(color, rast, clip, faces)
    inner = rast.mask[0].clone()
    inner[1:] &= rast.mask[0][:-1]
    inner[:-1] &= rast.mask[0][1:]
    inner[:, 1:] &= rast.mask[0][:, :-1]
    inner[:, :-1] &= rast.mask[0][:, 1:]
    assert inner.sum() > 20 and torch.equal(out[0][inner], color[0][inner])


def test_edge_topology():
    tetra = torch.tensor([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    neighbours = edge_topology(tetra)
    assert (neighbours >= 0).all() and (neighbours != torch.arange(4)[:, None]).all()
    for f in range(4):
        for k in range(3):
            shared = {int(tetra[f, (k + 1) % 3]), int(tetra[f, (k + 2) % 3])}
            assert shared <= set(tetra[neighbours[f, k]].tolist())
    assert (edge_topology(torch.tensor([[0, 1, 2]])) == -1).all()


def test_uv_rasterization_gives_each_texel_its_surface_point():
    # A unit square in the plane z = 0.25 mapped onto the whole texture; 3D point = (u, v, 0.25).
    uv = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    positions = torch.cat([uv, torch.full((4, 1), 0.25)], -1)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    height, width = 6, 8
    rast = rasterize_uv(uv, faces, (height, width))
    assert rast.mask.all()
    points = interpolate(positions[None], rast, faces)[0]
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    assert torch.allclose(points[..., 0], (cols + 0.5) / width, atol=1e-6)
    assert torch.allclose(points[..., 1], 1 - (rows + 0.5) / height, atol=1e-6)
    assert torch.allclose(points[..., 2], torch.full((height, width), 0.25))


@pytest.mark.gpu
def test_cuda_matches_cpu():
    clip, faces, resolution = _generic_scene()
    cpu = rasterize(clip.float(), faces, resolution)
    gpu = rasterize(clip.float().cuda(), faces.cuda(), resolution)
    assert torch.equal(cpu.triangle_id, gpu.triangle_id.cpu())
    assert torch.allclose(cpu.barycentric, gpu.barycentric.cpu(), atol=1e-5)

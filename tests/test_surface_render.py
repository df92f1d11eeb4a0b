"""The mesh renderer: a rasterized surface over the environment map, differentiable."""

import pytest
import torch
from builders import sphere_dmtet

RADIUS = 0.5


def test_surface_render_shows_the_mesh_over_the_environment_map_and_moves_it():
    from m3d.fields.field import Background
    from m3d.render.cameras import orbit_cameras
    from m3d.render.surface import render_surface

    surface = sphere_dmtet(16, RADIUS).surface()
    vertices = surface.vertices.detach().clone().requires_grad_()
    torch.manual_seed(0)
    background = Background(8)
    cameras = orbit_cameras(2, elevation=10.0, distance=2.0, focal=1.0)
    red = lambda p: torch.tensor([1.0, 0.0, 0.0]).expand(len(p), 3)  # noqa: E731
    out = render_surface(
        vertices, surface.faces, red, background, cameras, 32, ("albedo",) * 2, torch.zeros(2)
    )
    inside, outside = out.masks == 1, out.masks == 0  # not blended by the antialiasing
    assert inside.any() and outside.any()
    assert torch.allclose(out.images[inside], torch.tensor([1.0, 0.0, 0.0]), atol=1e-5)
    directions = cameras.rays(32, 32).directions[outside]
    with torch.no_grad():
        assert torch.allclose(out.images[outside], background(directions), atol=1e-5)
    # The sphere's radius seen at focal 1 from distance 2: its disc covers pi r^2 / ...
    expected = torch.pi * (RADIUS / (2**2 - RADIUS**2) ** 0.5) ** 2 * 32 * 32
    assert float(out.masks[0].detach().sum()) == pytest.approx(expected, rel=0.05)
    out.masks.sum().backward()
    assert vertices.grad.abs().sum() > 0, "the silhouette moves the vertices"


def test_a_backdrop_replaces_the_environment_map_behind_the_views_it_picks():
    from m3d.fields.field import Background
    from m3d.render.backdrop import Backdrop
    from m3d.render.cameras import orbit_cameras
    from m3d.render.surface import render_surface

    surface = sphere_dmtet(16, RADIUS).surface()
    torch.manual_seed(0)
    background = Background(8)
    cameras = orbit_cameras(2, elevation=10.0, distance=2.0, focal=1.0)
    albedo = torch.nn.Parameter(torch.tensor([0.2, 0.6, 0.1]))
    flat = lambda p: albedo.expand(len(p), 3)  # noqa: E731
    colors = torch.tensor([[0.9, 0.1, 0.8], [0.3, 0.3, 0.3]])
    backdrop = Backdrop(torch.tensor([True, False]), colors)
    args = (
        surface.vertices,
        surface.faces,
        flat,
        background,
        cameras,
        32,
        ("albedo",) * 2,
        torch.zeros(2),
    )
    out, plain = render_surface(*args, backdrop=backdrop), render_surface(*args)
    outside = out.masks == 0
    assert torch.allclose(out.images[0][outside[0]], colors[0]), "the picked view: its colour"
    assert torch.equal(out.images[1], plain.images[1]), "the other view: the environment map"
    assert torch.equal(out.masks, plain.masks)
    inside = out.masks[0] == 1
    assert torch.equal(out.images[0][inside], plain.images[0][inside]), "the mesh is unchanged"
    assert not torch.allclose(plain.images[0][outside[0]], colors[0])
    out.images[0].sum().backward()
    assert all(p.grad is None or not p.grad.any() for p in background.parameters()), (
        "a view over a solid colour teaches the map nothing"
    )
    assert albedo.grad.abs().sum() > 0

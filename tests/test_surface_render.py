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
    out = render_surface(vertices, surface.faces, red, background, cameras, 32, ("albedo",) * 2,
                         torch.zeros(2))  # fmt: skip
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

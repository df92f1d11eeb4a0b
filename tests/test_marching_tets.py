"""Tetrahedral grids, differentiable marching tetrahedra, and density isosurfaces."""

import math

import pytest
import torch
import trimesh

from m3d.errors import InputError
from m3d.geometry.isosurface import density_isosurface
from m3d.geometry.marching_tets import marching_tets
from m3d.geometry.tetgrid import tet_grid


def _mesh(surface):
    return trimesh.Trimesh(surface.vertices.detach().numpy(), surface.faces.numpy(), process=False)


def test_grid_is_conforming_and_fills_the_cube():
    grid = tet_grid(3)
    assert grid.vertices.shape == (64, 3) and grid.tets.shape == (6 * 27, 4)
    p = grid.vertices[grid.tets]
    volume = torch.linalg.det(p[:, 1:] - p[:, :1]).abs().sum() / 6
    assert torch.isclose(volume, torch.tensor(8.0)), "the tets tile [-1, 1]^3 without overlap"
    faces = torch.sort(grid.tets[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]], -1).values
    _, counts = torch.unique(faces.reshape(-1, 3), dim=0, return_counts=True)
    assert counts.max() == 2, "every inner triangle is shared by exactly two tets"


def test_sphere_sdf_gives_a_closed_outward_mesh_with_the_spheres_area_and_volume():
    grid = tet_grid(40)
    radius = 0.6  # grid vertices lie exactly on this sphere: zero SDF values are handled
    surface = marching_tets(grid.vertices, grid.vertices.norm(dim=-1) - radius, grid.tets)
    mesh = _mesh(surface)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0, "normals point outward"
    assert abs(mesh.volume / (4 / 3 * math.pi * radius**3) - 1) < 0.02
    assert abs(mesh.area / (4 * math.pi * radius**2) - 1) < 0.02


def test_gradients_reach_the_sdf_and_the_grid_positions():
    grid = tet_grid(6)
    positions = grid.vertices.double().requires_grad_()
    sdf = (grid.vertices.double().norm(dim=-1) - 0.55).requires_grad_()

    def area(positions, sdf):
        s = marching_tets(positions, sdf, grid.tets)
        tri = s.vertices[s.faces]
        return torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1).sum()

    area(positions, sdf).backward()
    index = int(sdf.grad.abs().argmax())
    step = torch.zeros_like(sdf)
    step[index] = 1e-6
    with torch.no_grad():
        numeric = (area(positions, sdf + step) - area(positions, sdf - step)) / 2e-6
    assert abs(numeric - sdf.grad[index]) < 1e-6 * max(1.0, abs(float(numeric)))
    assert positions.grad.abs().sum() > 0


def test_no_crossing_gives_an_empty_surface():
    grid = tet_grid(4)
    assert len(marching_tets(grid.vertices, torch.ones(len(grid.vertices)), grid.tets).faces) == 0
    assert len(marching_tets(grid.vertices, -torch.ones(len(grid.vertices)), grid.tets).faces) == 0


def _ball(peak: float, radius: float = 0.5):
    return lambda p: peak * (1 - p.norm(dim=-1) / radius).clamp_min(0) * 2


def test_density_isosurface_auto_threshold_and_tight_box():
    found = density_isosurface(_ball(40.0), radius=2.0, resolution=48)
    assert found.threshold == 10.0
    r = found.surface.vertices.norm(dim=-1)
    assert torch.allclose(r, torch.full_like(r, 0.5 * (1 - 10 / 80)), atol=0.01)
    low, high = found.box
    assert (high - low).max() < 1.5, "the second pass fits the object, not the whole cube"


def test_density_isosurface_falls_back_and_refuses_what_it_cannot_extract():
    found = density_isosurface(_ball(4.0), radius=2.0)  # never reaches 10
    assert found.threshold == pytest.approx(4.0, rel=0.05)
    with pytest.raises(InputError, match="the field is empty"):
        density_isosurface(lambda p: torch.zeros(len(p)), radius=2.0)
    with pytest.raises(InputError, match="--threshold 100: the field's density spans"):
        density_isosurface(_ball(40.0), radius=2.0, threshold=100.0)


def test_auto_threshold_keeps_the_known_good_per_sample_opacity():
    from m3d.geometry.isosurface import auto_threshold

    assert auto_threshold(1024) == 10.0 and auto_threshold(128) == 1.25
    diameter = 4.0  # of the bounding sphere: the step is diameter / samples
    assert math.isclose(auto_threshold(128) * diameter / 128, 10.0 * diameter / 1024)
    found = density_isosurface(_ball(40.0), radius=2.0, auto_level=auto_threshold(128))
    assert found.threshold == 1.25


def test_visiting_only_crossed_cells_gives_the_same_surface():
    from m3d.geometry.tetgrid import crossing_tets, tet_grid

    grid = tet_grid(10)
    generator = torch.Generator().manual_seed(3)
    sdf = (
        grid.vertices.norm(dim=-1)
        - 0.6
        + 0.2 * torch.randn(len(grid.vertices), generator=generator)
    )
    sdf[::17] = 0.0  # exact zeros count as outside in both
    full = marching_tets(grid.vertices, sdf, grid.tets)
    candidates = crossing_tets(10, sdf < 0)
    assert len(candidates) < len(grid.tets) and torch.all(candidates[1:] > candidates[:-1])
    culled = marching_tets(grid.vertices, sdf, grid.tets[candidates])
    assert torch.equal(full.vertices, culled.vertices) and torch.equal(full.faces, culled.faces)
    assert torch.equal(full.edges, culled.edges)

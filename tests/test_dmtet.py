"""DMTet: the deformable tetrahedral grid whose surface refine optimises."""

import torch
from builders import sphere_dmtet


def test_dmtet_gradients_reach_the_sdf_and_the_deformation():
    dmtet = sphere_dmtet().double()
    with torch.no_grad():
        dmtet.deformation.normal_(0, 0.5, generator=torch.Generator().manual_seed(0))
    surface = dmtet.surface()
    target = torch.randn(surface.vertices.shape, generator=torch.Generator().manual_seed(1))
    target = target.double()
    (surface.vertices * target).sum().backward()
    crossing = surface.edges.unique()
    assert (
        dmtet.sdf.grad[crossing].abs().sum() > 0
        and dmtet.deformation.grad[crossing].abs().sum() > 0
    )
    # Finite differences through the deformation of one vertex of a crossing edge.
    index = int(surface.edges[0, 0])
    analytic = dmtet.deformation.grad[index].clone()
    numeric = torch.zeros(3, dtype=torch.float64)
    for axis in range(3):
        values = []
        for sign in (1, -1):
            with torch.no_grad():
                dmtet.deformation[index, axis] += sign * 1e-6
                values.append(float((dmtet.surface().vertices * target).sum()))
                dmtet.deformation[index, axis] -= sign * 1e-6
        numeric[axis] = (values[0] - values[1]) / 2e-6
    assert analytic.abs().max() > 1e-3
    assert torch.allclose(analytic, numeric, rtol=1e-5, atol=1e-8), (analytic, numeric)


def test_deformation_moves_vertices_at_most_half_a_cell():
    dmtet = sphere_dmtet(8)
    with torch.no_grad():
        dmtet.deformation.fill_(50.0)
    moved = (dmtet.positions() - dmtet.rest_positions).abs()
    assert torch.allclose(moved, torch.full_like(moved, 1.6 / 16), atol=1e-5)


def test_distance_sdf_keeps_the_surface_and_gives_distances():
    from m3d.geometry.dmtet import BAND, DMTet, distance_sdf

    dmtet = DMTet(24, torch.full((3,), -1.0), torch.full((3,), 1.0))
    points, radius = dmtet.positions().detach(), 0.6
    with torch.no_grad():  # no distance, and clamped as a density's level difference is
        dmtet.sdf.copy_((3 * (points.square().sum(-1) - radius**2)).clamp(-1, 1))
    before = dmtet.surface().vertices.detach()
    assert float((dmtet.sdf.abs() == 1).float().mean()) > 0.5
    distance = distance_sdf(dmtet)
    cell = 2 / 24
    near = (points.norm(dim=-1) - radius).abs() < 3 * cell
    assert (distance - (points.norm(dim=-1) - radius))[near].abs().max() < 0.1 * cell
    assert torch.equal(torch.sign(distance), torch.sign(dmtet.sdf.detach()))
    far = (points.norm(dim=-1) - radius).abs() > 4 * cell  # beyond the band: clamped to it
    assert torch.allclose(distance[far].abs(), torch.tensor(BAND * cell))
    with torch.no_grad():
        dmtet.sdf.copy_(distance)
    after = dmtet.surface().vertices.detach()
    assert after.shape == before.shape  # the same crossings, in the same order
    assert (after - before).norm(dim=-1).max() < 0.1 * cell

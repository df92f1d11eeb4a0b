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

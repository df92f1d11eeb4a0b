"""Mesh operations: face and vertex normals, and the normal-consistency regularizer."""

import pytest
import torch
import torch.nn.functional as F
from builders import sphere_dmtet

from m3d.geometry.mesh_ops import face_normals, normal_consistency, vertex_normals
from m3d.render.raster import edge_topology


def test_normal_consistency_is_zero_when_flat_and_grows_with_the_fold():
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    flat = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    topology = edge_topology(faces)
    assert float(normal_consistency(flat, faces, topology)) == pytest.approx(0, abs=1e-7)
    folded = flat.clone()
    folded[3, 2] = 1.0  # the second face turns up by 45 degrees about the diagonal
    n = face_normals(folded, faces)
    expected = 1 - float((n[0] * n[1]).sum())
    assert float(normal_consistency(folded, faces, topology)) == pytest.approx(expected)
    assert 0.05 < expected < 0.5
    positions = folded.double().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda p: normal_consistency(p, faces, topology), (positions,), eps=1e-6
    )


def test_vertex_normals_of_a_sphere_point_outwards():
    surface = sphere_dmtet(24).surface()
    normals = vertex_normals(surface.vertices.detach(), surface.faces)
    radial = F.normalize(surface.vertices.detach(), dim=-1)
    assert (normals * radial).sum(-1).min() > 0.9

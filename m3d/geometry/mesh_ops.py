"""Operations on triangle meshes as tensors: normals and the normal-consistency regularizer."""

import torch
from jaxtyping import Float, Int
from torch import Tensor


def face_normals(vertices: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"]) -> Float[Tensor, "F 3"]:
    """Unit normals of counter-clockwise faces (zero for degenerate faces)."""
    a, b, c = vertices[faces].unbind(1)
    n = torch.linalg.cross(b - a, c - a)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def vertex_normals(
    vertices: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"]
) -> Float[Tensor, "V 3"]:
    """Unit vertex normals: the area-weighted mean of the adjacent faces' normals."""
    a, b, c = vertices[faces].unbind(1)
    weighted = torch.linalg.cross(b - a, c - a)  # length: twice the area
    summed = torch.zeros_like(vertices).index_add(
        0, faces.reshape(-1), weighted.repeat_interleave(3, 0)
    )
    return summed / summed.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def normal_consistency(
    vertices: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"], topology: Int[Tensor, "F 3"]
) -> Tensor:
    """Mean of 1 − cos of the angle between the normals of faces sharing an edge (Magic3D's
    regularizer of the angular difference of adjacent faces); `topology` as from
    m3d.render.raster.edge_topology. Zero for a flat mesh, 2 for folded-back neighbours."""
    normals = face_normals(vertices, faces)
    face = torch.arange(len(faces), device=faces.device)[:, None].expand_as(topology)
    pair = (topology >= 0) & (topology > face)  # each shared edge once
    if not pair.any():
        return vertices.new_zeros(())
    cos = (normals[face[pair]] * normals[topology[pair]]).sum(-1)
    return (1 - cos).mean()

"""Operations on triangle meshes as tensors: face adjacency, normals and the normal-consistency
regularizer."""

import torch
from jaxtyping import Float, Int
from torch import Tensor


def edge_topology(faces: Int[Tensor, "F 3"]) -> Int[Tensor, "F 3"]:
    """For each face and each edge (opposite vertex k), the face across it; -1 if none.

    Edges shared by more than two faces count as boundaries. Compute once per mesh topology and
    pass to `antialias` when rendering the same faces many times.
    """
    f = faces.long()
    count = f.shape[0]
    start, end = f[:, [1, 2, 0]].reshape(-1), f[:, [2, 0, 1]].reshape(-1)
    low, high = torch.minimum(start, end), torch.maximum(start, end)
    key = low * (int(f.max()) + 1 if count else 1) + high
    order = torch.argsort(key)
    sorted_key = key[order]
    neighbour = torch.full((3 * count,), -1, dtype=torch.long, device=f.device)
    if count < 2:
        return neighbour.view(count, 3)
    pair = sorted_key[1:] == sorted_key[:-1]  # i and i+1 share an edge
    before = torch.cat([pair.new_zeros(1), pair[:-1]])
    after = torch.cat([pair[1:], pair.new_zeros(1)])
    manifold = torch.nonzero(pair & ~before & ~after).squeeze(1)
    first, second = order[manifold], order[manifold + 1]
    neighbour[first], neighbour[second] = second // 3, first // 3
    return neighbour.view(count, 3)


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
    `edge_topology`. Zero for a flat mesh, 2 for folded-back neighbours."""
    normals = face_normals(vertices, faces)
    face = torch.arange(len(faces), device=faces.device)[:, None].expand_as(topology)
    pair = (topology >= 0) & (topology > face)  # each shared edge once
    if not pair.any():
        return vertices.new_zeros(())
    cos = (normals[face[pair]] * normals[topology[pair]]).sum(-1)
    return (1 - cos).mean()

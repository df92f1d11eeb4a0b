"""A differentiable triangle rasterizer in pure PyTorch, with nvdiffrast's model of the problem.

`rasterize` finds the visible triangle at each pixel centre (m3d.render.coverage: exact integer
coverage, top-left fill rule, near-plane clipping, z-buffer) and then computes perspective-correct
barycentrics and depth from the clip-space vertices with autograd, so `interpolate` is
differentiable with respect to vertex attributes and positions. `antialias` (m3d.render.antialias)
makes silhouettes move under image losses. `rasterize_uv` rasterizes a mesh in its UV layout for
texture baking. Works on CPU and CUDA tensors alike.

Conventions (docs/conventions.md): clip space is OpenGL's; image row 0 is the top (NDC y = +1);
pixel (i, j) is sampled at its centre. Depth is NDC z/w in [-1, 1], +inf where nothing is drawn.
"""

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

from m3d.render.antialias import antialias, edge_topology
from m3d.render.coverage import visible_triangles

__all__ = [
    "Rasterization",
    "antialias",
    "edge_topology",
    "interpolate",
    "rasterize",
    "rasterize_uv",
]


@dataclass(frozen=True)
class Rasterization:
    """Per pixel: the visible triangle (-1: none), its barycentrics and the depth there."""

    triangle_id: Int[Tensor, "B H W"]
    barycentric: Float[Tensor, "B H W 3"]
    depth: Float[Tensor, "B H W"]

    @property
    def mask(self) -> Tensor:
        """Bool[B, H, W]: where a triangle is drawn."""
        return self.triangle_id >= 0


def rasterize(
    clip_pos: Float[Tensor, "*batch V 4"], faces: Int[Tensor, "F 3"], resolution: tuple[int, int]
) -> Rasterization:
    """Rasterize triangles given by homogeneous clip-space vertices into (H, W) = `resolution`."""
    clip = clip_pos if clip_pos.dim() == 3 else clip_pos[None]
    height, width = resolution
    triangle_id = visible_triangles(clip, faces, height, width)
    barycentric, depth = _barycentrics(clip, faces, triangle_id)
    return Rasterization(triangle_id=triangle_id, barycentric=barycentric, depth=depth)


def interpolate(
    attr: Float[Tensor, "*batch V C"], rast: Rasterization, faces: Int[Tensor, "F 3"]
) -> Float[Tensor, "B H W C"]:
    """Per-vertex attributes (batch B or 1) at every pixel; zero where nothing is drawn."""
    attr = attr if attr.dim() == 3 else attr[None]
    batch, height, width = rast.triangle_id.shape
    image, tri = _covered(rast.triangle_id)
    corners = faces.long()[tri]  # (N, 3)
    source = image if attr.shape[0] == batch else torch.zeros_like(image)
    values = attr[source[:, None], corners]  # (N, 3, C)
    weights = rast.barycentric.reshape(-1, 3)[_flat(rast.triangle_id)]
    covered = (weights[..., None] * values).sum(1)
    out = attr.new_zeros(batch * height * width, attr.shape[-1])
    out = out.index_put((_flat(rast.triangle_id),), covered)
    return out.view(batch, height, width, -1)


def rasterize_uv(
    uv: Float[Tensor, "V 2"], faces: Int[Tensor, "F 3"], resolution: tuple[int, int]
) -> Rasterization:
    """Rasterize a mesh in its UV layout: per texel, the triangle and barycentrics.

    UV (0, 0) is the bottom-left corner of the texture image and (1, 1) the top-right (OpenGL
    and OBJ convention), so texel (row i, col j) has its centre at u = (j + 0.5) / W,
    v = 1 - (i + 0.5) / H. `interpolate(positions, rast, faces)` then gives each texel's 3D point.
    """
    clip = torch.cat([uv * 2 - 1, torch.zeros_like(uv[:, :1]), torch.ones_like(uv[:, :1])], -1)
    return rasterize(clip, faces, resolution)


def _flat(triangle_id: Tensor) -> Tensor:
    return torch.nonzero(triangle_id.reshape(-1) >= 0).squeeze(1)


def _covered(triangle_id: Tensor) -> tuple[Tensor, Tensor]:
    """Image index and triangle id of every covered pixel, in flat pixel order."""
    flat = triangle_id.reshape(-1)
    index = _flat(triangle_id)
    pixels_per_image = triangle_id.shape[1] * triangle_id.shape[2]
    return index // pixels_per_image, flat[index]


def _barycentrics(
    clip: Float[Tensor, "B V 4"], faces: Int[Tensor, "F 3"], triangle_id: Int[Tensor, "B H W"]
) -> tuple[Float[Tensor, "B H W 3"], Float[Tensor, "B H W"]]:
    """Perspective-correct barycentrics and NDC depth at covered pixel centres, differentiably.

    For a pixel with NDC position q = (x, y, 1) and triangle vertices V_k = (x_k, y_k, w_k), the
    barycentrics are b_k = e_k / sum(e) with e_k = q . (V_{k+1} x V_{k+2}) (homogeneous
    rasterization), valid for clipped triangles too since it needs no projected vertex.
    """
    batch, height, width = triangle_id.shape
    index = _flat(triangle_id)
    image, tri = _covered(triangle_id)
    pixel = index % (height * width)
    row, col = pixel // width, pixel % width
    qx = (col.to(clip.dtype) + 0.5) * (2.0 / width) - 1.0
    qy = 1.0 - (row.to(clip.dtype) + 0.5) * (2.0 / height)
    q = torch.stack([qx, qy, torch.ones_like(qx)], -1)  # (N, 3)
    vertices = clip[image[:, None], faces.long()[tri]]  # (N, 3, 4)
    xyw = vertices[..., [0, 1, 3]]
    e = torch.stack(
        [
            (q * torch.linalg.cross(xyw[:, (k + 1) % 3], xyw[:, (k + 2) % 3])).sum(-1)
            for k in range(3)
        ],
        -1,
    )
    bary = e / e.sum(-1, keepdim=True)
    z = (bary * vertices[..., 2]).sum(-1) / (bary * vertices[..., 3]).sum(-1)
    flat_bary = clip.new_zeros(batch * height * width, 3).index_put((index,), bary)
    flat_depth = clip.new_full((batch * height * width,), float("inf")).index_put((index,), z)
    return flat_bary.view(batch, height, width, 3), flat_depth.view(batch, height, width)

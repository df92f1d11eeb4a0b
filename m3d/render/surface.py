"""Rendering a triangle mesh with a volume texture: the fine stage's renderer (Magic3D §4.2).

The mesh is rasterized (m3d.render.raster); at each covered pixel the texture is queried at the
pixel's 3D point and shaded with the interpolated vertex normal and the view's point light
(m3d.render.shading); elsewhere the environment map gives the colour of the pixel's ray (or a
solid colour, for the views a `Backdrop` picks). The composite is antialiased along
silhouettes, which is how image losses move the mesh's outline; inside it, gradients reach the
vertices through the interpolated points and normals.

A mesh file's colours are not a volume texture: `VertexAlbedo` gives per-vertex values (colours,
or UVs) that are interpolated at each pixel and then looked up (identity, or a texture image).
"""

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from m3d.geometry.mesh_ops import vertex_normals
from m3d.render.backdrop import Backdrop
from m3d.render.cameras import Cameras
from m3d.render.raster import antialias, edge_topology, interpolate, rasterize
from m3d.render.shading import shade


@dataclass(frozen=True)
class VertexAlbedo:
    """Albedo from per-vertex `values` interpolated at each pixel, then passed to `lookup`."""

    values: Float[Tensor, "V C"]
    lookup: Callable[[Tensor], Tensor] = lambda interpolated: interpolated


def texture_lookup(texture: Float[Tensor, "H W 3"]) -> Callable[[Tensor], Tensor]:
    """Bilinear samples of a texture image at UVs ((0, 0): bottom-left, repeating)."""
    image = texture.permute(2, 0, 1)[None]

    def lookup(uv: Float[Tensor, "N 2"]) -> Float[Tensor, "N 3"]:
        inside = (uv >= 0) & (uv <= 1)
        wrapped = torch.where(inside, uv, uv - uv.floor())  # glTF's default: repeat
        grid = torch.stack([wrapped[:, 0] * 2 - 1, 1 - wrapped[:, 1] * 2], -1)[None, None]
        sampled = F.grid_sample(image.to(uv), grid, align_corners=False, padding_mode="border")
        return sampled[0, :, 0].T

    return lookup


@dataclass(frozen=True)
class SurfaceRender:
    images: Float[Tensor, "B H W 3"]  # composited over the background, antialiased
    masks: Float[Tensor, "B H W"]  # antialiased coverage


def render_surface(
    vertices: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    albedo: Callable[[Tensor], Tensor] | VertexAlbedo,
    background: Callable[[Tensor], Tensor],
    cameras: Cameras,
    resolution: int,
    modes: tuple[str, ...],
    mix: Float[Tensor, " B"],
    topology: Int[Tensor, "F 3"] | None = None,
    backdrop: Backdrop | None = None,
) -> SurfaceRender:
    """Images of the mesh from `cameras`, one shading mode (and soft mix) per view, over the
    environment map `background` (or `backdrop`'s solid colours behind the views it picks)."""
    batch, size = len(cameras), resolution
    homogeneous = torch.cat([vertices, torch.ones_like(vertices[:, :1])], -1)
    clip = torch.einsum("bij,vj->bvi", cameras.mvp(size, size).to(vertices), homogeneous)
    rast = rasterize(clip, faces, (size, size))
    covered = rast.mask.reshape(-1)
    points = interpolate(vertices[None], rast, faces).reshape(-1, 3)[covered]
    normals = interpolate(vertex_normals(vertices, faces)[None], rast, faces)
    normals = normals.reshape(-1, 3)[covered]
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    view = torch.arange(batch, device=vertices.device)[:, None].expand(-1, size * size)
    view = view.reshape(-1)[covered]
    lights = cameras.light_position.to(vertices)
    if isinstance(albedo, VertexAlbedo):
        values = interpolate(albedo.values[None].to(vertices), rast, faces)
        colors = albedo.lookup(values.reshape(-1, values.shape[-1])[covered])
    else:
        colors = albedo(points)
    color = shade(colors, normals, points, view, lights, modes, mix)
    directions = cameras.rays(size, size).directions.to(vertices)
    sky = background(directions.reshape(-1, 3))
    sky = sky if backdrop is None else backdrop.fill(sky)
    image = sky.index_put((torch.nonzero(covered)[:, 0],), color)
    image = image.view(batch, size, size, 3)
    mask = rast.mask.to(vertices.dtype)[..., None]
    topology = edge_topology(faces) if topology is None else topology
    both = antialias(torch.cat([image, mask], -1), rast, clip, faces, topology)
    return SurfaceRender(both[..., :3], both[..., 3])

"""Renders of world scenes with the project rasterizer: the builtin priors' training images.

Cameras and lights come from the paper's distributions (m3d.render.cameras); shading is one of
albedo-only, textureless, diffuse, or Magic3D's soft mix of albedo and diffuse; backgrounds are
random solid colours or vertical gradients. Images are rendered at twice the size and averaged
down (antialiasing, and prefiltering of patterns too fine for the resolution). Everything random
comes from one generator: equal seeds give equal images.
"""

from dataclasses import dataclass
from functools import cache

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from m3d.render.cameras import Cameras
from m3d.render.raster import antialias, edge_topology, interpolate, rasterize
from m3d.render.shading import SHADINGS, shade
from m3d.world.appearance import COVERAGE, PERIOD, pattern_mask, pattern_visibility, rgb
from m3d.world.captions import Description, caption, with_view
from m3d.world.objects import object_mesh

SUPERSAMPLE = 2


@dataclass(frozen=True)
class Render:
    """Images (B, H, W, 3) in [0, 1] (sRGB), object masks (B, H, W), the shading of each, and
    each image's prompt: the caption with the view-dependent suffix of its camera."""

    images: Float[Tensor, "B H W 3"]
    masks: Float[Tensor, "B H W"]
    shadings: tuple[str, ...]
    prompts: tuple[str, ...]


def render(
    description: Description,
    cameras: Cameras,
    resolution: int,
    generator: torch.Generator,
    shading: str = "random",
) -> Render:
    """Render `description` from every camera; `shading` is one of SHADINGS or 'random'."""
    # 1. Rasterize the canonical mesh at SUPERSAMPLE times the size.
    mesh = object_mesh(description.object)
    size = resolution * SUPERSAMPLE
    vertices, faces = torch.from_numpy(mesh.vertices), torch.from_numpy(mesh.faces)
    homogeneous = torch.cat([vertices, torch.ones(len(vertices), 1)], -1)
    clip = torch.einsum("bij,vj->bvi", cameras.mvp(size, size), homogeneous)
    rast = rasterize(clip, faces, (size, size))
    points = interpolate(vertices[None], rast, faces)
    # 2. Albedo from part colours and the pattern, at each pixel's 3D point; flat face normals.
    distance = (points - cameras.position[:, None, None, :]).norm(dim=-1)
    pixels_per_period = (
        PERIOD * cameras.focal[:, None, None] * resolution / distance.clamp_min(1e-6)
    )
    albedo = _albedo(description, mesh, rast.triangle_id, points, pixels_per_period)
    normals = _face_normals(vertices, faces)[rast.triangle_id.clamp_min(0)]
    # 3. Shading and background, then antialiased compositing and downsampling.
    batch = len(cameras)
    modes = (
        tuple(SHADINGS[int(i)] for i in torch.randint(0, 4, (batch,), generator=generator))
        if shading == "random"
        else (shading,) * batch
    )
    # One soft-shading mix per soft view, drawn in view order.
    mix = torch.zeros(batch)
    for b, mode in enumerate(modes):
        if mode == "soft":
            mix[b] = torch.rand((), generator=generator)
    view = torch.arange(batch)[:, None, None].expand(albedo.shape[:3]).reshape(-1)
    flat = [t.reshape(-1, 3) for t in (albedo, normals, points)]
    color = shade(*flat, view, cameras.light_position, modes, mix).view(albedo.shape)
    mask = rast.mask.float()[..., None]
    background = backgrounds(batch, size, generator)
    image = mask * color + (1 - mask) * background
    both = antialias(torch.cat([image, mask], -1), rast, clip, faces, _topology(description.object))
    small = F.avg_pool2d(both.permute(0, 3, 1, 2), SUPERSAMPLE).permute(0, 2, 3, 1)
    text = caption(description)
    prompts = tuple(with_view(text, view) for view in cameras.view_labels())
    return Render(small[..., :3].clamp(0, 1), small[..., 3], modes, prompts)


def _albedo(description, mesh, triangle_id, points, pixels_per_period) -> Tensor:
    """Part colours, and the pattern on the main part, filtered to what the resolution shows."""
    part_colors = torch.tensor([rgb(description.color_of(p)) for p in mesh.parts])
    part = torch.from_numpy(mesh.face_part)[triangle_id.clamp_min(0)]
    albedo = part_colors[part]
    if description.pattern == "plain":
        return albedo
    base, ink = part_colors[0], torch.tensor(rgb(description.pattern_color))
    shown = pattern_mask(description.pattern, points.reshape(-1, 3)).view(part.shape)
    sharp = torch.where(shown[..., None], ink, base)
    coverage = COVERAGE[description.pattern]
    average = base * (1 - coverage) + ink * coverage
    visible = pattern_visibility(pixels_per_period)[..., None]
    patterned = average + visible * (sharp - average)
    return torch.where((part == 0)[..., None], patterned, albedo)


def _face_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    a, b, c = vertices[faces].unbind(1)
    n = torch.linalg.cross(b - a, c - a)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def backgrounds(batch: int, size: int, generator: torch.Generator) -> Tensor:
    """Solid colours or vertical gradients between two random colours, (B, size, 1, 3) to
    broadcast over columns: the backgrounds the builtin priors learned (and personalize puts a
    cut-out subject on)."""
    top, bottom = torch.rand(batch, 2, 3, generator=generator).unbind(1)
    gradient = torch.rand(batch, generator=generator) < 0.5
    bottom = torch.where(gradient[:, None], bottom, top)
    t = torch.linspace(0, 1, size)[None, :, None, None]
    return top[:, None, None, :] * (1 - t) + bottom[:, None, None, :] * t


@cache
def _topology(name: str) -> Tensor:
    return edge_topology(torch.from_numpy(object_mesh(name).faces))

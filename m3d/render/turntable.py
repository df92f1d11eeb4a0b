"""Turntables: an object from evenly spaced azimuths, textured and shaded without texture.

`turntable` renders any `Viewable` (a field through the volume renderer, a mesh through the
rasterizer) into two rows of frames, textured (diffuse-lit) and shaded without texture (grey).
`grid_image` lays them out as one image (what `m3d render` writes as a PNG, and
`preview_image` gives for the stages' `--preview DIR`), `animation_frames` side by side for a
GIF or an MP4.
"""

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor

from m3d.formats.meshes import read_mesh
from m3d.geometry.mesh_ops import edge_topology
from m3d.geometry.occupancy import OccupancyGrid
from m3d.render.cameras import Cameras, orbit_cameras
from m3d.render.surface import VertexAlbedo, render_surface, texture_lookup
from m3d.render.volume import render_volume

MODES = ("diffuse", "textureless")


DISTANCE = 2.5  # the turntable cameras' distance; further for objects that would not fit
FAR = 2.0  # a mesh file further than this from the origin (the coarse stage's bound) is rescaled


def white_background(directions: Tensor) -> Tensor:
    """The plain background of `m3d render`: white in every direction."""
    return torch.ones_like(directions)


@dataclass(frozen=True)
class Viewable:
    """Something to look at: `draw(cameras, size, mode)` gives (len(cameras), size, size, 3);
    `radius`, where known, bounds it about the origin."""

    draw: Callable[[Cameras, int, str], Tensor]
    radius: float | None = None


def fitting_distance(radius: float | None) -> float:
    """A camera distance at which a sphere of `radius` fits the view (focal 1: the half-width
    subtends atan(1/2), so the sphere fits from sqrt(5) radius) with a little margin."""
    return DISTANCE if radius is None else max(DISTANCE, 2.4 * radius)


def field_viewable(geometry, background, cfg) -> Viewable:
    """A coarse field, volume-rendered at twice its training samples per ray."""
    device = next(geometry.parameters()).device
    grid = OccupancyGrid(cfg.occupancy_resolution, cfg.bound_radius, init=0.0, decay=1.0)
    for seed in range(2):  # the field as it is now, not an optimizer's lagging grid
        grid.update(lambda p: geometry.density(p.to(device)), torch.Generator().manual_seed(seed))

    def draw(cameras: Cameras, size: int, mode: str) -> Tensor:
        views = [
            render_volume(
                geometry,
                background,
                cameras[i : i + 1],
                size,
                torch.Generator().manual_seed(0),
                grid,
                cfg.samples_per_ray * 2,
                cfg.bound_radius,
                (mode,),
                torch.zeros(1),
            )
            .images[0]
            .cpu()
            for i in range(len(cameras))
        ]
        return torch.stack(views)

    return Viewable(draw)


def mesh_viewable(vertices: Tensor, faces: Tensor, albedo, background, chunk: int = 4) -> Viewable:
    """A triangle mesh, rasterized; `albedo` a volume texture or a VertexAlbedo."""
    topology = edge_topology(faces)

    def draw(cameras: Cameras, size: int, mode: str) -> Tensor:
        images = []
        for start in range(0, len(cameras), chunk):
            part = cameras[start : start + chunk].to(vertices.device)
            out = render_surface(
                vertices,
                faces,
                albedo,
                background,
                part,
                size,
                (mode,) * len(part),
                torch.zeros(len(part)),
                topology,
            )
            images.append(out.images.cpu())
        return torch.cat(images).clamp(0, 1)

    return Viewable(draw, float(vertices.detach().norm(dim=-1).max()) if len(vertices) else None)


def mesh_file_viewable(path: str | Path) -> Viewable:
    """A mesh file in the world frame on a white background, coloured by its texture or vertex
    colours, else grey; one that would not fit the view (further than `FAR` from the origin) is
    centred and scaled to 0.8."""
    data = read_mesh(path)
    vertices = torch.from_numpy(data.vertices).float()
    if vertices.norm(dim=-1).max() > FAR:
        centre = (vertices.min(0).values + vertices.max(0).values) / 2
        vertices = (vertices - centre) * (0.8 / (vertices - centre).norm(dim=-1).max())
    if data.texture is not None:
        albedo = VertexAlbedo(
            torch.from_numpy(data.uv), texture_lookup(torch.from_numpy(data.texture))
        )
    elif data.vertex_colors is not None:
        albedo = VertexAlbedo(torch.from_numpy(data.vertex_colors))
    else:
        albedo = VertexAlbedo(torch.full((len(vertices), 3), 0.7))
    return mesh_viewable(vertices, torch.from_numpy(data.faces), albedo, white_background)


@torch.no_grad()
def turntable(
    viewable: Viewable, views: int = 8, size: int = 128, elevation: float = 15.0
) -> Float[Tensor, "2 N H W 3"]:
    """(2, views, size, size, 3): shaded frames, then textureless ones, from cameras far
    enough for the whole object to show."""
    distance = fitting_distance(viewable.radius)
    cameras = orbit_cameras(views, elevation=elevation, distance=distance, focal=1.0)
    return torch.stack([viewable.draw(cameras, size, mode) for mode in MODES])


def grid_image(frames: Float[Tensor, "2 N H W 3"]) -> Float[Tensor, "H2 W2 3"]:
    """A turntable as one image: shaded views in the top row, textureless below."""
    return torch.cat([torch.cat(list(row), 1) for row in frames], 0)


def animation_frames(frames: Float[Tensor, "2 N H W 3"]) -> Float[Tensor, "N H W2 3"]:
    """A turntable as an animation: each frame the shaded view beside the textureless one."""
    _, views, height, width, _ = frames.shape
    return frames.permute(1, 2, 0, 3, 4).reshape(views, height, 2 * width, 3)


def preview_image(viewable: Viewable, views: int = 8, size: int = 128) -> Float[Tensor, "H W 3"]:
    """The stages' `--preview` image: a turntable grid of `views` views of `size` pixels,
    pixels in [0, 1] (the coarse stage draws its field at size 96, refine its mesh at 128)."""
    return grid_image(turntable(viewable, views, size))

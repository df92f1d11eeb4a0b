"""Turntables: an object from evenly spaced azimuths, shaded and textureless.

`turntable` renders any `Viewable` (a field through the volume renderer, a mesh through the
rasterizer) into two rows of frames, shaded (diffuse) and textureless; `m3d render` writes them
as a PNG grid, a GIF or an MP4, and the stages' `--preview DIR` images are the same grids.
"""

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from m3d.render.cameras import Cameras, orbit_cameras

MODES = ("diffuse", "textureless")


DISTANCE = 2.5  # the turntable cameras' distance; further for objects that would not fit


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
    from m3d.geometry.occupancy import OccupancyGrid
    from m3d.render.volume import render_volume

    device = next(geometry.parameters()).device
    grid = OccupancyGrid(cfg.occupancy_resolution, cfg.bound_radius, init=0.0, decay=1.0)
    for seed in range(2):  # the field as it is now, not an optimizer's lagging grid
        grid.update(lambda p: geometry.density(p.to(device)), torch.Generator().manual_seed(seed))

    def draw(cameras: Cameras, size: int, mode: str) -> Tensor:
        views = [
            render_volume(
                geometry, background, cameras[i : i + 1], size,
                torch.Generator().manual_seed(0), grid, cfg.samples_per_ray * 2,
                cfg.bound_radius, (mode,), torch.zeros(1),
            ).images[0].cpu()
            for i in range(len(cameras))
        ]  # fmt: skip
        return torch.stack(views)

    return Viewable(draw)


def mesh_viewable(vertices: Tensor, faces: Tensor, albedo, background, chunk: int = 4) -> Viewable:
    """A triangle mesh, rasterized; `albedo` a volume texture or a VertexAlbedo."""
    from m3d.render.raster import edge_topology
    from m3d.render.surface import render_surface

    topology = edge_topology(faces)

    def draw(cameras: Cameras, size: int, mode: str) -> Tensor:
        images = []
        for start in range(0, len(cameras), chunk):
            part = cameras[start : start + chunk].to(vertices.device)
            out = render_surface(
                vertices, faces, albedo, background, part, size, (mode,) * len(part),
                torch.zeros(len(part)), topology,
            )  # fmt: skip
            images.append(out.images.cpu())
        return torch.cat(images).clamp(0, 1)

    return Viewable(draw, float(vertices.detach().norm(dim=-1).max()) if len(vertices) else None)


@torch.no_grad()
def turntable(
    viewable: Viewable, views: int = 8, size: int = 128, elevation: float = 15.0
) -> Tensor:
    """(2, views, size, size, 3): shaded frames, then textureless ones, from cameras far
    enough for the whole object to show."""
    distance = fitting_distance(viewable.radius)
    cameras = orbit_cameras(views, elevation=elevation, distance=distance, focal=1.0)
    return torch.stack([viewable.draw(cameras, size, mode) for mode in MODES])


def grid_image(frames: Tensor) -> Tensor:
    """A turntable as one image: shaded views in the top row, textureless below."""
    return torch.cat([torch.cat(list(row), 1) for row in frames], 0)


def field_turntable(run, path: Path, views: int = 8, size: int = 96) -> None:
    """The coarse stage's preview PNG."""
    frames = turntable(field_viewable(run.geometry, run.background, run.cfg), views, size)
    write_png(path, grid_image(frames))


def mesh_turntable(model, path: Path, views: int = 8, size: int = 128) -> None:
    """The refine stage's preview PNG."""
    with torch.no_grad():
        surface = model.dmtet.surface()
    viewable = mesh_viewable(surface.vertices, surface.faces, model.material, model.background)
    write_png(path, grid_image(turntable(viewable, views, size)))


def write_png(path: Path, pixels: torch.Tensor) -> None:
    """Write (H, W, 3) pixels in [0, 1] as a PNG, atomically."""
    from m3d.cli.io import Output
    from m3d.formats.images import encode_image

    Output.prepare(str(path), binary=True, overwrite=True).write(encode_image(pixels.numpy()))

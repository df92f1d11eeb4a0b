"""Preview turntables: the object from evenly spaced azimuths, shaded and textureless.

The `--preview DIR` images of the stages, and (issue 8) what `m3d render` builds on.
"""

from pathlib import Path

import torch

from m3d.render.cameras import orbit_cameras


@torch.no_grad()
def field_turntable(run, path: Path, views: int = 8, size: int = 96) -> None:
    """Write a PNG: the field's shaded views on top, textureless views below."""
    from m3d.geometry.occupancy import OccupancyGrid
    from m3d.render.volume import render_volume

    cfg = run.cfg
    device = next(run.geometry.parameters()).device
    grid = OccupancyGrid(cfg.occupancy_resolution, cfg.bound_radius, init=0.0, decay=1.0)
    for seed in range(2):  # the field as it is now, not the optimizer's lagging grid
        grid.update(
            lambda p: run.geometry.density(p.to(device)), torch.Generator().manual_seed(seed)
        )
    cameras = orbit_cameras(views, elevation=15.0, distance=2.5, focal=1.0)
    rows = []
    for mode in ("diffuse", "textureless"):
        images = [
            render_volume(
                run.geometry,
                run.background,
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
            for i in range(views)
        ]
        rows.append(torch.cat(images, 1))
    write_png(path, torch.cat(rows, 0))


def write_png(path: Path, pixels: torch.Tensor) -> None:
    """Write (H, W, 3) pixels in [0, 1] atomically (OpenImageIO writes to a temporary file)."""
    import tempfile

    from m3d.cli.io import Output
    from m3d.formats.images import write_image

    with tempfile.TemporaryDirectory() as folder:
        temporary = Path(folder) / "preview.png"
        write_image(temporary, pixels.numpy())
        Output.prepare(str(path), binary=True, overwrite=True).write(temporary.read_bytes())


@torch.no_grad()
def mesh_turntable(model, path: Path, views: int = 8, size: int = 128) -> None:
    """Write a PNG: the refined mesh's diffuse views on top, textureless views below."""
    from m3d.render.surface import render_surface

    surface = model.dmtet.surface()
    cameras = orbit_cameras(views, elevation=15.0, distance=2.5, focal=1.0)
    rows = []
    for mode in ("diffuse", "textureless"):
        out = render_surface(
            surface.vertices,
            surface.faces,
            model.material,
            model.background,
            cameras.to(surface.vertices.device),
            size,
            (mode,) * views,
            torch.zeros(views),
        )
        rows.append(torch.cat(list(out.images.cpu()), 1))
    write_png(path, torch.cat(rows, 0).clamp(0, 1))

"""The stages' `--preview DIR` images: a turntable grid (m3d.render.turntable) written as a PNG."""

from pathlib import Path

import torch

from m3d.render.turntable import field_viewable, preview_image


def field_turntable(run, path: Path, views: int = 8, size: int = 96) -> None:
    """The coarse stage's preview PNG."""
    viewable = field_viewable(run.geometry, run.background, run.cfg)
    write_png(path, preview_image(viewable, views, size))


def mesh_turntable(model, path: Path, views: int = 8, size: int = 128) -> None:
    """The refine stage's preview PNG."""
    from m3d.stages.field_mesh import mesh_model_viewable

    write_png(path, preview_image(mesh_model_viewable(model), views, size))


def write_png(path: Path, pixels: torch.Tensor) -> None:
    """Write (H, W, 3) pixels in [0, 1] as a PNG, atomically."""
    from m3d.formats.atomic import atomic_write
    from m3d.formats.images import encode_image

    atomic_write(Path(path), encode_image(pixels.numpy()), overwrite=True)

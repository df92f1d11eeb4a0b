"""A PNG of a turntable grid (m3d.render.turntable.preview_image), written atomically."""

from pathlib import Path

import torch


def write_png(path: Path, pixels: torch.Tensor) -> None:
    """Write (H, W, 3) pixels in [0, 1] as a PNG, atomically."""
    from m3d.formats.atomic import atomic_write
    from m3d.formats.images import encode_image

    atomic_write(Path(path), encode_image(pixels.numpy()), overwrite=True)

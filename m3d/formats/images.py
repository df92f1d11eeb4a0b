"""Image files, through OpenImageIO: 8-bit PNG now, EXR and others by extension later."""

from pathlib import Path

import numpy as np

from m3d.errors import M3dError


def write_image(path: str | Path, pixels: np.ndarray) -> None:
    """Write (H, W, C) pixels in [0, 1] (or uint8) to `path`; the extension picks the format."""
    import OpenImageIO as oiio

    data = (
        pixels if pixels.dtype == np.uint8 else (np.clip(pixels, 0, 1) * 255 + 0.5).astype(np.uint8)
    )
    height, width, channels = data.shape
    output = oiio.ImageOutput.create(str(path))
    if output is None:
        raise M3dError(f"{path}: cannot write this image format ({oiio.geterror()})")
    try:
        if not output.open(str(path), oiio.ImageSpec(width, height, channels, oiio.UINT8)):
            raise M3dError(f"{path}: cannot open for writing ({output.geterror()})")
        output.write_image(np.ascontiguousarray(data))
    finally:
        output.close()


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, C) uint8 pixels of an image file."""
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(str(path))
    if image is None:
        raise M3dError(f"{path}: cannot read image ({oiio.geterror()})")
    try:
        return image.read_image(format=oiio.UINT8)
    finally:
        image.close()

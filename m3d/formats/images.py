"""Image files, through OpenImageIO: 8-bit PNG (and the other 8-bit formats), half-float EXR."""

from pathlib import Path

import numpy as np

from m3d.errors import M3dError


def write_image(path: str | Path, pixels: np.ndarray) -> None:
    """Write (H, W, C) pixels in [0, 1] (or uint8) to `path`; the extension picks the format
    (.exr: linear half floats, unclamped; others: 8 bits)."""
    import OpenImageIO as oiio

    if Path(path).suffix.lower() == ".exr":
        data, kind = np.asarray(pixels, dtype=np.float32), oiio.HALF
        if pixels.dtype == np.uint8:
            data = data / 255
    else:
        data, kind = pixels, oiio.UINT8
        if pixels.dtype != np.uint8:
            data = (np.clip(pixels, 0, 1) * 255 + 0.5).astype(np.uint8)
    height, width, channels = data.shape
    output = oiio.ImageOutput.create(str(path))
    if output is None:
        raise M3dError(f"{path}: cannot write this image format ({oiio.geterror()})")
    try:
        if not output.open(str(path), oiio.ImageSpec(width, height, channels, kind)):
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

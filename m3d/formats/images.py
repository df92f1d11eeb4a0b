"""Image files, through OpenImageIO: 8-bit PNG (and the other 8-bit formats), half-float EXR;
and the pictures a user gives (`read_picture`: PNG, JPEG, TIFF, EXR, any bit depth)."""

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from m3d.errors import InputError, M3dError


def write_image(path: str | Path, pixels: np.ndarray) -> None:
    """Write (H, W, C) pixels in [0, 1] (or uint8) to `path`; the extension picks the format
    (.exr: linear half floats, unclamped; others: 8 bits)."""
    import OpenImageIO as oiio

    if Path(path).suffix.lower() == ".exr":
        data, kind = np.asarray(pixels, dtype=np.float32), oiio.HALF
        if pixels.dtype == np.uint8:
            data = data / 255
    else:
        data, kind = as_uint8(pixels), oiio.UINT8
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


def encode_image(pixels: np.ndarray, file_format: str = "png") -> bytes:
    """The bytes of an image file of sRGB `pixels`: 8-bit PNG, or EXR (half floats, converted
    to the linear values EXR files hold), through OpenImageIO."""
    import tempfile

    if file_format == "exr":
        pixels = srgb_to_linear(pixels)
    with tempfile.TemporaryDirectory() as folder:  # OpenImageIO writes files, not bytes
        path = Path(folder) / f"image.{file_format}"
        write_image(path, pixels)
        return path.read_bytes()


def as_uint8(pixels: np.ndarray) -> np.ndarray:
    """Pixels in [0, 1] (clamped) as 8-bit values, rounded; uint8 pixels as they are."""
    if pixels.dtype == np.uint8:
        return np.ascontiguousarray(pixels)
    return np.ascontiguousarray((np.clip(pixels, 0, 1) * 255 + 0.5).astype(np.uint8))


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    values = np.clip(values, 0, 1)
    return np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """The inverse of `srgb_to_linear` on [0, 1]."""
    values = np.clip(values, 0, 1)
    return np.where(values <= 0.0031308, values * 12.92, 1.055 * values ** (1 / 2.4) - 0.055)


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


@dataclass(frozen=True)
class Picture:
    """A picture a user gave: the sha256 of its file, its sRGB colour (H, W, 3) float32 in [0, 1]
    (an EXR's linear values turned into sRGB, grey repeated) and its alpha channel (H, W)
    float32 in [0, 1], or None when it has none."""

    sha256: str
    color: np.ndarray
    alpha: np.ndarray | None


def read_picture(path: str | Path, min_side: int = 1) -> Picture:
    """The picture at `path`; a missing, unreadable, damaged or non-finite image, or one under
    `min_side` pixels on a side, is an InputError that says so."""
    import OpenImageIO as oiio

    file = Path(path)
    if not file.is_file():
        raise InputError(f"{path}: no such image file; give PNG, JPEG, TIFF or EXR pictures")
    data = file.read_bytes()
    image = oiio.ImageInput.open(str(file))
    if image is None:
        oiio.geterror()  # clear it: OpenImageIO keeps the last error per thread
        raise InputError(f"{path}: not an image OpenImageIO can read; give PNG, JPEG, TIFF or EXR")
    try:
        spec = image.spec()
        if min(spec.width, spec.height) < min_side:
            raise InputError(
                f"{path}: {spec.width}x{spec.height} pixels shows no subject; give pictures of "
                f"at least {min_side}x{min_side} (a few hundred pixels is typical)"
            )
        pixels = image.read_image(format=oiio.FLOAT)
        alpha_channel, linear = spec.alpha_channel, image.format_name() == "openexr"
    finally:
        image.close()
    if pixels is None:
        raise InputError(f"{path}: damaged image (its pixels cannot be read)")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, -1)
    if not np.isfinite(pixels).all():
        raise InputError(f"{path}: the image holds NaN or infinite values")
    alpha = None
    if alpha_channel >= 0:
        alpha = np.clip(pixels[..., alpha_channel], 0, 1)
        pixels = np.delete(pixels, alpha_channel, axis=-1)
    color = pixels[..., :3] if pixels.shape[-1] >= 3 else np.repeat(pixels[..., :1], 3, -1)
    color = linear_to_srgb(color) if linear else np.clip(color, 0, 1)
    return Picture(hashlib.sha256(data).hexdigest(), color.astype(np.float32), alpha)

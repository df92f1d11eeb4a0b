"""Image files, through OpenImageIO: 8-bit PNG (and the other 8-bit formats), half-float EXR;
and the pictures a user gives (`read_picture`: PNG, JPEG, TIFF, EXR, any bit depth).

Images m3d is handed are opened with `open_image`: its header's pixel count is bounded before
any pixel is decoded (a 69-byte PNG can claim 20000x20000 pixels), and what the decoders print
on their own (libpng's "libpng error: ...") is kept off stderr: the reason is in m3d's one line.
"""

import contextlib
import hashlib
import os
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from m3d.errors import InputError, M3dError

MAX_PIXELS = 50_000_000  # 8000x6000 and more; m3d resizes what it reads to a prior's size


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

    with open_image(path, "give a PNG, JPEG, TIFF or EXR image") as image:
        return read_pixels(image, path, oiio.UINT8)


@contextlib.contextmanager
def open_image(path: str | Path, what_to_do: str) -> Iterator:
    """An OpenImageIO ImageInput of the image file at `path`, closed afterwards; a file it
    cannot open, or whose header claims more than MAX_PIXELS, is an InputError that ends with
    `what_to_do`."""
    import OpenImageIO as oiio

    with quiet_decoders():
        image = oiio.ImageInput.open(str(path))
    if image is None:
        reason = _first_line(oiio.geterror())  # read, so that it is cleared too
        raise InputError(f"{path}: not an image OpenImageIO can read ({reason}); {what_to_do}")
    try:
        spec = image.spec()
        pixels = spec.width * spec.height * max(1, spec.depth)
        if pixels > MAX_PIXELS:
            raise InputError(
                f"{path}: {spec.width}x{spec.height} pixels ({pixels / 1e6:.0f} megapixels) is "
                f"more than m3d decodes ({MAX_PIXELS / 1e6:.0f} megapixels); scale the picture "
                "down"
            )
        yield image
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
    with open_image(file, "give PNG, JPEG, TIFF or EXR") as image:
        spec = image.spec()
        if min(spec.width, spec.height) < min_side:
            raise InputError(
                f"{path}: {spec.width}x{spec.height} pixels shows no subject; give pictures of "
                f"at least {min_side}x{min_side} (a few hundred pixels is typical)"
            )
        pixels = read_pixels(image, file, oiio.FLOAT).astype(np.float32, copy=False)
        alpha_channel, linear = spec.alpha_channel, image.format_name() == "openexr"
    if not np.isfinite(pixels).all():
        raise InputError(f"{path}: the image holds NaN or infinite values")
    alpha = None
    if alpha_channel >= 0:
        alpha = np.clip(pixels[..., alpha_channel], 0, 1)
        pixels = np.delete(pixels, alpha_channel, axis=-1)
    color = pixels[..., :3] if pixels.shape[-1] >= 3 else np.repeat(pixels[..., :1], 3, -1)
    color = linear_to_srgb(color) if linear else np.clip(color, 0, 1)
    return Picture(hashlib.sha256(data).hexdigest(), color.astype(np.float32), alpha)


def read_pixels(image, path: str | Path, pixel_format) -> np.ndarray:
    """The (H, W, C) pixels of an `open_image` in OpenImageIO's `pixel_format`; pixels that
    cannot be decoded are an InputError naming the decoder's reason."""
    with quiet_decoders():
        pixels = image.read_image(format=pixel_format)
    if pixels is None:
        reason = _first_line(image.geterror())
        raise InputError(f"{path}: damaged image (its pixels cannot be read: {reason})")
    spec = image.spec()
    return np.asarray(pixels).reshape(spec.height, spec.width, -1)


@contextlib.contextmanager
def quiet_decoders() -> Iterator[None]:
    """Keep what native decoders write to file descriptor 2 themselves off stderr (OpenImageIO
    reports the same reason through its errors, which m3d's messages name)."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (AttributeError, OSError, ValueError):  # no descriptor 2 to guard
        yield
        return
    try:
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def _first_line(text: str) -> str:
    """The most telling line of a decoder's error text: its longest (libpng's says where and
    what), or a word for none."""
    lines = [line.strip() for line in (text or "").splitlines() if line.strip()]
    return max(lines, key=len) if lines else "no reason given"

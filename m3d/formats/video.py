"""Turntable animations: GIF through Pillow, MP4 (H.264) through PyAV.

Frames are (n, h, w, 3) float arrays in [0, 1]; both writers return the file's bytes, so the
command writes them atomically like any other output.
"""

import io

import numpy as np

from m3d.errors import M3dError
from m3d.formats.images import as_uint8


def encode_gif(frames: np.ndarray, fps: float) -> bytes:
    """An endlessly looping GIF (256-colour palette per frame)."""
    from PIL import Image

    images = [Image.fromarray(as_uint8(frame)) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(
        buffer,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
    )
    return buffer.getvalue()


def encode_mp4(frames: np.ndarray, fps: float) -> bytes:
    """H.264 in an MP4 container (yuv420p, which players expect; odd sizes padded to even)."""
    try:
        import av
    except ImportError:
        raise M3dError("writing .mp4 needs PyAV: pip install av") from None
    from fractions import Fraction

    pixels = as_uint8(frames)
    height, width = pixels.shape[1] + pixels.shape[1] % 2, pixels.shape[2] + pixels.shape[2] % 2
    pixels = np.pad(
        pixels,
        ((0, 0), (0, height - pixels.shape[1]), (0, width - pixels.shape[2]), (0, 0)),
        mode="edge",
    )
    buffer = io.BytesIO()
    with av.open(buffer, mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"crf": "18"}
        for frame in pixels:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    return buffer.getvalue()

"""The images of a subject to personalize a prior on (`m3d personalize`): read, checked,
framed, centre-cropped to a square and resized to a prior's size.

PNG, JPEG, TIFF and EXR are read through OpenImageIO (EXR holds linear values, which are turned
into sRGB as the other formats hold). A file name may say from where the subject is seen
(`mug-front.png`: front, side, back or overhead), as the stages' view-dependent prompts do. An
image with an alpha channel is a cut-out: each time it
is used it is composited over a random background of the kind the builtin priors learned (solid
colours and vertical gradients); an image without one (a subject on a plain background), or
whose alpha cuts nothing out, is used as it is. Cut-outs are framed first (`framed`): the prior
learns the subject's size in the frame as part of its appearance, and the stages' cameras frame
an object closer than a photograph does.
"""

import hashlib
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from m3d.errors import InputError

MIN_SIDE = 8  # pixels: a smaller image shows no subject
SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")


@dataclass(frozen=True)
class SubjectImage:
    """One image of the subject: sRGB colour (3, H, W) in [0, 1], and alpha (1, H, W) or None."""

    name: str
    sha256: str
    rgb: Float[Tensor, "3 H W"]
    alpha: Float[Tensor, "1 H W"] | None

    @property
    def view(self) -> str | None:
        """The view its file name names as a word (`mug-front.png`, `side_2.jpg`), or None."""
        from m3d.world.captions import VIEWS

        words = re.split(r"[^a-z]+", Path(self.name).stem.lower())
        named = [view for view in VIEWS if view in words]
        return named[0] if len(named) == 1 else None

    def record(self) -> dict:
        """What a personalized prior records of the image it was trained on."""
        height, width = self.rgb.shape[1:]
        return {"name": self.name, "sha256": self.sha256, "size": [width, height]}


def read_subject(paths: list[str]) -> list[SubjectImage]:
    """The subject's images; a missing, unreadable or too small image is an InputError."""
    if not paths:
        raise InputError(
            "no images given: pass 4 to 6 pictures of the subject, e.g. "
            "m3d personalize photos/*.png --token '[V]' --class-word mug -o mug.prior"
        )
    return [read_one(path) for path in paths]


def read_one(path: str) -> SubjectImage:
    import OpenImageIO as oiio

    from m3d.formats.images import open_image, read_pixels

    file = Path(path)
    if not file.is_file():
        raise InputError(f"{path}: no such image file; give PNG, JPEG, TIFF or EXR pictures")
    with open_image(file, "give PNG, JPEG, TIFF or EXR") as image:
        spec = image.spec()
        if min(spec.width, spec.height) < MIN_SIDE:
            raise InputError(
                f"{path}: {spec.width}x{spec.height} pixels shows no subject; give pictures of "
                f"at least {MIN_SIDE}x{MIN_SIDE} (a few hundred pixels is typical)"
            )
        pixels = read_pixels(image, file, oiio.FLOAT).astype(np.float32, copy=False)
        alpha_channel, linear = spec.alpha_channel, image.format_name() == "openexr"
    if not np.isfinite(pixels).all():
        raise InputError(f"{path}: the image holds NaN or infinite values")
    alpha = None
    if alpha_channel >= 0:
        alpha = np.clip(pixels[..., alpha_channel], 0, 1)
        pixels = np.delete(pixels, alpha_channel, axis=-1)
        if not (alpha > 0.5).any():
            raise InputError(
                f"{path}: the alpha channel is transparent everywhere, so no subject is left; "
                "give a cut-out whose subject is opaque, or a picture without alpha"
            )
        if (alpha >= 0.5).all():
            alpha = None  # nothing cut out: an opaque picture
    color = pixels[..., :3] if pixels.shape[-1] >= 3 else np.repeat(pixels[..., :1], 3, -1)
    if linear:
        from m3d.formats.images import linear_to_srgb

        color = linear_to_srgb(color)
    rgb = torch.from_numpy(np.ascontiguousarray(np.clip(color, 0, 1))).permute(2, 0, 1).float()
    mask = None if alpha is None else torch.from_numpy(np.ascontiguousarray(alpha))[None].float()
    with open(file, "rb") as opened:
        digest = hashlib.file_digest(opened, "sha256").hexdigest()
    return SubjectImage(file.name, digest, rgb, mask)


def framed(images: list[SubjectImage], span: float) -> list[SubjectImage]:
    """The images with each cut-out cropped to a square around its subject (alpha above 0.5),
    scaled by one factor for all of them so that the subject spans `span` of the square's side
    in the median cut-out (views keep their sizes relative to each other), or less where the
    largest subject would not fit its square whole; where the square leaves the picture it is
    transparent. Opaque images, and every image when `span` is 0, are returned as they are."""
    boxes = {i: _subject_box(image) for i, image in enumerate(images) if image.alpha is not None}
    boxes = {i: box for i, box in boxes.items() if box is not None}
    if not span or not boxes:
        return list(images)
    spans = [max(box[2], box[3]) / min(images[i].rgb.shape[1:]) for i, box in boxes.items()]
    zoom = min(span / float(np.median(spans)), 1 / max(spans))
    out = list(images)
    for i, (x, y, width, height) in boxes.items():
        image = images[i]
        side = max(1, round(min(image.rgb.shape[1:]) / zoom))
        left, top = round(x + width / 2 - side / 2), round(y + height / 2 - side / 2)
        both = torch.cat([image.rgb, image.alpha])
        square = both.new_zeros(4, side, side)
        rows = slice(max(top, 0), min(top + side, both.shape[1]))
        cols = slice(max(left, 0), min(left + side, both.shape[2]))
        square[:, rows.start - top : rows.stop - top, cols.start - left : cols.stop - left] = both[
            :, rows, cols
        ]
        out[i] = replace(image, rgb=square[:3], alpha=square[3:])
    return out


def _subject_box(image: SubjectImage) -> tuple[int, int, int, int] | None:
    """(x, y, width, height) in pixels of the cut-out's opaque part, None when there is none."""
    solid = image.alpha[0] > 0.5
    rows, cols = torch.nonzero(solid.any(1)), torch.nonzero(solid.any(0))
    if len(rows) == 0:
        return None
    top, bottom, left, right = int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
    return left, top, right - left + 1, bottom - top + 1


def fitted(image: SubjectImage, size: int) -> tuple[Tensor, Tensor | None]:
    """Colour (3, size, size) and alpha (or None), centre-cropped to a square and resized
    (averaging when shrinking)."""
    height, width = image.rgb.shape[1:]
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    both = image.rgb if image.alpha is None else torch.cat([image.rgb, image.alpha])
    square = both[:, top : top + side, left : left + side][None]
    resized = F.interpolate(square, size=(size, size), mode="bilinear", antialias=True)
    resized = resized[0].clamp(0, 1)
    return (resized[:3], None) if image.alpha is None else (resized[:3], resized[3:])


def composited(
    rgb: Float[Tensor, "3 H W"], alpha: Tensor | None, generator: torch.Generator
) -> Float[Tensor, "3 H W"]:
    """A cut-out over a random background (drawn from `generator`); an opaque image as it is."""
    if alpha is None:
        return rgb
    from m3d.world.render import backgrounds

    background = backgrounds(1, rgb.shape[-1], generator)[0].permute(2, 0, 1)
    return alpha * rgb + (1 - alpha) * background

"""Reference images that guide an SDS stage beside its prompt (the paper's style-guided
synthesis, docs/style.md): `--style IMAGE` gives every view one style image, `--reference
VIEW=IMAGE` (front, side, back, overhead) gives each view the image of the labelled direction
nearest to where its camera looks from (content transfer).

`guided` resolves what a caller gave into a `Guide` (the pictures, read and checked) and the
config that records them (the files' sha256 in `style_image` and `reference_images`, beside the
weights and the threshold); a resumed run must be given the images it was made with. The
runner encodes the guide once per run with each prior that reads images (`Guide.encoded`):
the stage's prior, and the pixel prior beside a latent one when it is image-conditioned too.
"""

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from m3d.errors import InputError
from m3d.formats.images import Picture, read_picture
from m3d.priors.load import LoadedPrior
from m3d.priors.references import DIRECTIONS, References

WORKS = (
    "give a prior trained with reference images (a prior file of the builtin recipes with "
    "--reference) or Stable Diffusion with an IP-Adapter (--prior diffusers:PATH#ip-adapter=DIR)"
)
"""What a prior without image conditioning could be replaced with."""


@dataclass(frozen=True)
class Guide:
    """A run's reference images: "style" alone, or labelled directions (DIRECTIONS), each a
    (1, 3, H, W) picture in [0, 1] (an alpha channel composited over white)."""

    images: Mapping[str, Tensor]

    def encoded(self, prior, pixel=None) -> "Encoded":
        """The images as `prior` reads them, and as the pixel prior beside it does where it
        reads images (else None: it scores with the text alone)."""
        beside = None
        if pixel is not None and pixel.image_conditioned:
            beside = References.encode(pixel, self.images)
        return Encoded(References.encode(prior, self.images), beside)


@dataclass(frozen=True)
class Encoded:
    """A guide encoded once per run: the stage's prior's rows, and the pixel prior's (or None)."""

    prior: References
    pixel: References | None = None


def guided(
    given, cfg: Any, prior: LoadedPrior, source: str, resumed: bool
) -> tuple[Any, Guide | None]:
    """The config that records the images `given` names (`given.style`, `given.references`)
    and their guide (None: no images); a resumed run (`resumed`, with `cfg` its recorded
    config) must be given the same files. Weights or a threshold given without an image, an
    image for a prior that reads none, or a picture that cannot be read are InputErrors."""
    pictures = _pictures(given)
    options = given.options
    if not pictures:
        unused = [k for k in ("style_weights", "style_below") if options.get(k) is not None]
        if unused and not resumed:
            flag = "--" + unused[0].replace("_", "-")
            raise InputError(
                f"{flag}: weighs the image guidance; give --style IMAGE or --reference VIEW=IMAGE"
            )
    recorded = _hashes(pictures)
    if resumed:
        _check_resumed(cfg, recorded, source)
    else:  # a new run records the images it is given, and only those
        style = recorded.pop("style", "")
        cfg = replace(cfg, style_image=style, reference_images=_labelled(recorded))
    if not pictures:
        return cfg, None
    if not prior.model.image_conditioned:
        flag = "--style" if "style" in pictures else "--reference"
        raise InputError(f"{flag}: --prior {prior.name} has no image conditioning; {WORKS}")
    return cfg, Guide({label: picture_tensor(p) for label, p in pictures.items()})


def _pictures(given) -> dict[str, Picture]:
    """The style picture, or the labelled ones, read and checked (a label not among
    DIRECTIONS, or a style and references together, refused)."""
    references = dict(given.references or {})
    if given.style is not None and references:
        raise InputError("--style and --reference: give a style image or content references")
    unknown = sorted(set(references) - set(DIRECTIONS))
    if unknown:
        views = ", ".join(DIRECTIONS)
        raise InputError(f"--reference {unknown[0]}=...: not a view; use one of {views}")
    named = {"style": given.style} if given.style is not None else references
    return {label: _read(label, value) for label, value in named.items()}


def _read(label: str, value: str | Picture) -> Picture:
    if isinstance(value, Picture):
        return value
    try:
        return read_picture(value)
    except InputError as error:
        flag = "--style" if label == "style" else f"--reference {label}"
        raise InputError(f"{flag}: {error}") from None


def picture_tensor(picture: Picture) -> Tensor:
    """(1, 3, H, W) in [0, 1]: the picture's colour, over white where it is transparent."""
    color = picture.color
    if picture.alpha is not None:
        alpha = picture.alpha[..., None]
        color = color * alpha + (1 - alpha)
    return torch.from_numpy(np.ascontiguousarray(color, dtype=np.float32)).permute(2, 0, 1)[None]


def _hashes(pictures: Mapping[str, Picture]) -> dict[str, str]:
    return {label: picture.sha256 for label, picture in pictures.items()}


def _labelled(hashes: Mapping[str, str]) -> tuple[str, ...]:
    """VIEW=sha256 of each reference, in DIRECTIONS order."""
    return tuple(f"{view}={hashes[view]}" for view in DIRECTIONS if view in hashes)


def _check_resumed(cfg: Any, given: Mapping[str, str], source: str) -> None:
    """A resumed run is given the images it recorded, no more and no fewer."""
    style = dict(given)
    mine_style, mine_refs = style.pop("style", ""), _labelled(style)
    if (mine_style, mine_refs) == (cfg.style_image, cfg.reference_images):
        return
    if cfg.style_image:
        made = f"the style image sha256 {cfg.style_image[:12]}…"
    elif cfg.reference_images:
        made = "the references " + ", ".join(_short(r) for r in cfg.reference_images)
    else:
        made = "no reference images"
    if mine_style:
        got = f"--style sha256 {mine_style[:12]}…"
    elif mine_refs:
        got = "--reference " + ", ".join(_short(r) for r in mine_refs)
    else:
        got = "none"
    had = bool(cfg.style_image or cfg.reference_images)
    what = "give the images it was made with" if had else "leave --style and --reference out"
    raise InputError(f"--resume {source}: the run was made with {made}, not {got}; {what}")


def _short(labelled: str) -> str:
    view, _, digest = labelled.partition("=")
    return f"{view} sha256 {digest[:12]}…"

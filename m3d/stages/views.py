"""Turntables of checkpoints and mesh files: what `m3d render` writes, the stages' --preview
images, and a batch job's turntable.

A field checkpoint is volume-rendered; a dmtet checkpoint's mesh is rasterized, coloured by its
volume texture; a mesh file is drawn with its texture or vertex colours (m3d.render.turntable).
A turntable is written as a PNG grid (textured views above textureless ones), or as a GIF or
MP4 whose frames show both side by side.
"""

from pathlib import Path

from m3d.errors import InputError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.images import encode_image
from m3d.formats.meshes import MESH_SUFFIXES
from m3d.formats.video import encode_gif, encode_mp4
from m3d.render.turntable import (
    Viewable,
    animation_frames,
    field_viewable,
    grid_image,
    mesh_file_viewable,
    mesh_viewable,
    preview_image,
    turntable,
    white_background,
)
from m3d.stages.config import PREVIEW_VIEWS, TurntableConfig
from m3d.stages.surfaces import dmtet_surface, field_modules

FORMATS = (".png", ".gif", ".mp4")


def checkpoint_viewable(checkpoint: Checkpoint, source: str, background=None) -> Viewable:
    """A field checkpoint (volume-rendered) or a dmtet checkpoint (its mesh, rasterized,
    coloured by its volume texture), ready to draw over `background` (directions to colours;
    None: the checkpoint's environment map)."""
    if checkpoint.manifest.kind == "dmtet":
        model, surface = dmtet_surface(checkpoint, source)
        behind = model.background if background is None else background
        return mesh_viewable(surface.vertices, surface.faces, model.material, behind)
    cfg, geometry, environment = field_modules(checkpoint, source)
    return field_viewable(geometry, environment if background is None else background, cfg)


def is_mesh_file(path: str | None) -> bool:
    """Whether `path` names a mesh file (by its extension), not a checkpoint."""
    return path not in (None, "-") and Path(path).suffix.lower() in MESH_SUFFIXES


def check_turntable(target: str, cfg: TurntableConfig, mesh_file: bool, source: str) -> str:
    """The turntable format `target`'s extension names (one of FORMATS), refused now if it is
    none of them or if `cfg` asks a mesh file for an environment map it does not have."""
    suffix = Path(target).suffix.lower()
    if suffix not in FORMATS:
        raise InputError(
            f"{target}: unknown turntable format {suffix or '(no extension)'!r}; "
            f"use one of {', '.join(FORMATS)}"
        )
    if mesh_file and cfg.background == "environment":
        raise InputError(
            f"{source}: --background environment: a mesh file has no environment map; "
            "use a checkpoint or --background white"
        )
    return suffix


def turntable_bytes(viewable: Viewable, suffix: str, cfg: TurntableConfig) -> bytes:
    """The turntable of `viewable` as a file of the format `suffix` names (one of FORMATS)."""
    views = cfg.views or (8 if suffix == ".png" else 48)
    frames = turntable(viewable, views, cfg.size, cfg.elevation)
    if suffix == ".png":
        return encode_image(grid_image(frames).numpy())
    encode = encode_gif if suffix == ".gif" else encode_mp4
    return encode(animation_frames(frames).numpy(), cfg.fps)


def viewable(path: str | None, checkpoint: Checkpoint | None, cfg: TurntableConfig) -> Viewable:
    """What to draw over the background `cfg` names: `checkpoint` (read from `path`), or without
    one the mesh file at `path`."""
    if checkpoint is None:
        return mesh_file_viewable(path)
    behind = white_background if cfg.background == "white" else None
    return checkpoint_viewable(checkpoint, path or "<stdin>", behind)


def preview_bytes(checkpoint: Checkpoint, source: str, size: int) -> bytes:
    """A stage's --preview image of its result: a PNG turntable grid over the environment map
    the stage trains with, `size` pixels a view."""
    pixels = preview_image(checkpoint_viewable(checkpoint, source), PREVIEW_VIEWS, size)
    return encode_image(pixels.numpy())

"""`m3d render`: a turntable of any checkpoint or mesh file, as a PNG grid, a GIF or an MP4."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import file_output_options, input_argument
from m3d.cli.options import Finite

FORMATS = (".png", ".gif", ".mp4")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Render a turntable.")
@input_argument
@file_output_options("The turntable: .png (a grid of views), .gif or .mp4 (an animation).")
@click.option(
    "--views",
    type=click.IntRange(1, 720),
    default=None,
    help="Views around the object [default: 8 for .png, 48 for .gif and .mp4].",
)
@click.option("--size", type=click.IntRange(16, 2048), default=256, show_default=True,
              help="Side of each view (pixels).")  # fmt: skip
@click.option("--elevation", type=Finite(-89, 89), default=15.0, show_default=True,
              help="Camera elevation (degrees).")  # fmt: skip
@click.option("--fps", type=Finite(1, 120), default=12.0, show_default=True,
              help="Frames per second of .gif and .mp4.")  # fmt: skip
@click.option(
    "--background",
    type=click.Choice(("white", "environment")),
    default="white",
    show_default=True,
    help="Behind the object: white, or a checkpoint's learned environment map.",
)
@verbosity_options
def render(input_path, output_path, views, size, elevation, fps, background, overwrite) -> None:
    """Render INPUT (stdin by default) from evenly spaced azimuths, textured and shaded.

    INPUT is a field checkpoint (volume-rendered), a dmtet checkpoint (its mesh, rasterized,
    coloured by its volume texture) or a mesh file (.glb, .gltf, .obj, .ply, .off, .stl;
    coloured by its texture or vertex colours, else grey), on white whatever it is (or on a
    checkpoint's environment map with --background environment). A .png holds the textured,
    lit views in a row above the same views shaded without texture (grey, for the shape); each
    frame of a .gif or .mp4 shows both side by side. The stages' --preview images are made by
    the same code, on the environment map the stage trains with.

    \b
    Examples:
      m3d render cube.mesh.m3d -o cube.png
      m3d render cube.glb -o cube.gif --views 36 --size 192
      m3d coarse "a red cube" | m3d render -o coarse.mp4 --elevation 30 --background environment
    """
    from pathlib import Path

    from m3d.cli.io import Output
    from m3d.errors import InputError
    from m3d.formats.meshes import MESH_SUFFIXES

    suffix = Path(output_path).suffix.lower()
    if suffix not in FORMATS:
        raise InputError(
            f"{output_path}: unknown turntable format {suffix or '(no extension)'!r}; "
            f"use one of {', '.join(FORMATS)}"
        )
    mesh_file = input_path not in (None, "-") and Path(input_path).suffix.lower() in MESH_SUFFIXES
    if mesh_file and background == "environment":
        raise InputError(
            f"{input_path}: --background environment: a mesh file has no environment map; "
            "use a checkpoint or --background white"
        )
    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    views = views or (8 if suffix == ".png" else 48)
    from m3d.render.turntable import animation_frames, grid_image, turntable

    frames = turntable(_viewable(input_path, mesh_file, background), views, size, elevation)
    if suffix == ".png":
        from m3d.formats.images import encode_image

        output.write(encode_image(grid_image(frames).numpy()))
        return
    from m3d.formats.video import encode_gif, encode_mp4

    encode = encode_gif if suffix == ".gif" else encode_mp4
    output.write(encode(animation_frames(frames).numpy(), fps))


def _viewable(path: str | None, mesh_file: bool, background: str):
    """What INPUT holds, ready to draw over `background`."""
    from m3d.render.turntable import mesh_file_viewable, white_background

    if mesh_file:
        return mesh_file_viewable(path)
    from m3d.cli.io import read_checkpoint
    from m3d.stages.field_mesh import checkpoint_viewable

    checkpoint = read_checkpoint(path, ("field", "dmtet"), needed_by="render")
    behind = white_background if background == "white" else None
    return checkpoint_viewable(checkpoint, path or "<stdin>", behind)

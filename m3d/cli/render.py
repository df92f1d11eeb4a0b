"""`m3d render`: a turntable of any checkpoint or mesh file, as a PNG grid, a GIF or an MP4."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import file_output_options, input_argument
from m3d.cli.options import config_options
from m3d.stages.config import TurntableConfig

OPTIONS = ("views", "size", "elevation", "fps", "background")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Render a turntable.")
@input_argument
@file_output_options("The turntable: .png (a grid of views), .gif or .mp4 (an animation).")
@config_options(TurntableConfig, OPTIONS)
@verbosity_options
def render(input_path, output_path, overwrite, **options) -> None:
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
    from m3d.cli.io import Output, read_checkpoint
    from m3d.stages import views
    from m3d.stages.config import override

    cfg = override(TurntableConfig(), options)
    mesh_file = views.is_mesh_file(input_path)
    suffix = views.check_turntable(output_path, cfg, mesh_file, input_path)
    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    read = None if mesh_file else read_checkpoint(input_path, ("field", "dmtet"), "render")
    output.write(views.turntable_bytes(views.viewable(input_path, read, cfg), suffix, cfg))

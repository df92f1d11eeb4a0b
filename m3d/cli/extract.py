"""`m3d extract`: a coarse field checkpoint to a dmtet checkpoint (SDF on a tetrahedral grid)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import input_argument, output_options
from m3d.cli.options import EXTRACT_OPTIONS, config_options, preset_option
from m3d.stages.config import ExtractConfig


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Field to a tetrahedral-grid SDF.")
@input_argument
@config_options(ExtractConfig, EXTRACT_OPTIONS, {"threshold": "auto|X"})
@preset_option
@output_options
@verbosity_options
def extract(**params) -> None:
    """Turn a coarse field checkpoint (INPUT, stdin by default) into a dmtet checkpoint.

    The density becomes a signed distance on a deformable tetrahedral grid fitted to the
    object, the colour field becomes the mesh's volume texture and the environment map is
    kept; `m3d refine` optimizes the result. The automatic threshold is the known-good iso-level
    scaled to the field's ray-marching step; a level that gives no surface is an error.

    \b
    Examples:
      m3d extract cube.field.m3d -o cube.dmtet.m3d
      m3d coarse "a red cube" | m3d extract --grid 64 | m3d refine > cube.mesh.m3d
      m3d extract cube.field.m3d --threshold 2.5 -o cube.dmtet.m3d
    """
    from m3d.cli.runs import Run
    from m3d.stages import extract as stage

    run = Run.prepare("extract", params)
    todo = stage.resolve(run.given(params))
    run.write(stage.run(todo.input, todo.cfg, source=todo.source))

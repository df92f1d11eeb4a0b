"""`m3d extract`: a coarse field checkpoint to a dmtet checkpoint (SDF on a tetrahedral grid)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import input_argument, output_options
from m3d.cli.options import config_options, given, preset_option
from m3d.stages.config import ExtractConfig

EXTRACT_OPTIONS = ("grid", "threshold")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Field to a tetrahedral-grid SDF.")
@input_argument
@config_options(ExtractConfig, EXTRACT_OPTIONS, {"threshold": "auto|X"})
@preset_option
@output_options
@verbosity_options
def extract(input_path, preset, output_path, overwrite, **values) -> None:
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
    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.stages.config import default_preset, override, preset_config

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    preset = preset or default_preset(resolve_device().type)
    cfg = override(preset_config(preset, "extract"), given(values, EXTRACT_OPTIONS))
    checkpoint = read_checkpoint(input_path, ("field",), needed_by="extract")
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.stages import extract as stage

    result = stage.run(checkpoint, cfg, source=input_path or "<stdin>")
    output.write(checkpoint_to_bytes(result))

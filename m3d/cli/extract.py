"""`m3d extract`: a coarse field checkpoint to a dmtet checkpoint (SDF on a tetrahedral grid)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import input_argument, output_options


def threshold_value(value: str | None) -> str | None:
    """'auto' or a number, as the extract config records it (None: the preset's)."""
    from m3d.errors import InputError

    if value is None or value == "auto":
        return value
    try:
        float(value)
    except ValueError:
        raise InputError(f"--threshold {value!r}: give 'auto' or a number, e.g. 1.5") from None
    return value


def extract_options(f):
    f = click.option(
        "--threshold",
        default=None,
        metavar="auto|X",
        help="Density level of the surface [default: auto].",
    )(f)
    return click.option(
        "--grid", type=click.IntRange(4, 512), default=None, help="Grid cells per side."
    )(f)


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Field to a tetrahedral-grid SDF.")
@input_argument
@extract_options
@click.option("--preset", default=None, help="paper or cpu [default: cpu, paper on CUDA].")
@output_options
@verbosity_options
def extract(input_path, grid, threshold, preset, output_path, overwrite) -> None:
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

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    cfg = extract_config(preset, grid, threshold, resolve_device().type)
    checkpoint = read_checkpoint(input_path, ("field",), needed_by="extract")
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.stages.extract import extract as stage

    output.write(checkpoint_to_bytes(stage(checkpoint, input_path or "<stdin>", cfg)))


def extract_config(preset, grid, threshold, device_type: str):
    from m3d.stages.config import default_preset, override, preset_config

    cfg = preset_config(preset or default_preset(device_type), "extract")
    return override(cfg, {"grid": grid, "threshold": threshold_value(threshold)})

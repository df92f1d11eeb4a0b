"""`m3d edit FIELD --prompt NEW`: fine-tune a field towards a new prompt (paper §6)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.guidance import guidance_options
from m3d.cli.io import input_argument, output_options
from m3d.cli.options import (
    SCORED,
    config_options,
    preset_option,
    seed_option,
    stage_prior_options,
)
from m3d.cli.runs import pixel_prior_option, run_options
from m3d.stages.config import EditConfig

OPTIONS = (*SCORED, "keep_geometry", "structure_weight", "keep_collapsed")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Edit a field with a new prompt.")
@input_argument
@click.option("--prompt", default=None, help="The new prompt (required for a new edit).")
@stage_prior_options("latent", "pixel")
@pixel_prior_option
@preset_option
@config_options(EditConfig, OPTIONS)
@guidance_options(EditConfig)
@seed_option(default=None, help="Random seed [default: the input's].")
@run_options("edit.png")
@output_options
@verbosity_options
def edit(**params) -> None:
    """Fine-tune the field of INPUT (stdin by default) so that its renders match --prompt.

    INPUT is a field checkpoint from `m3d coarse` (or an earlier edit). The field keeps its
    architecture and is scored by a latent prior (and the pixel prior that comes with it,
    --pixel-prior) with the new prompt; --keep-geometry keeps its
    density exactly and changes the appearance only. Writes a field checkpoint to OUTPUT (stdout
    by default) for `m3d refine`, `m3d extract` or `m3d export` (docs/edit.md).

    \b
    Examples:
      m3d edit cube.field.m3d --prompt "a blue cube" -o blue.field.m3d
      m3d edit cube.field.m3d --prompt "a blue cube" | m3d refine | m3d export -o blue.glb
      m3d edit cube.field.m3d --prompt "a blue cube" --keep-geometry -o b.m3d --save-every 50
      m3d edit --resume b.m3d -o b.m3d --overwrite
      m3d edit cube.field.m3d --prompt "a cube" --prior styled.prior --style blue.png -o b.m3d
    """
    from m3d.cli.runs import Run
    from m3d.stages import edit as stage

    run = Run.prepare("edit", params, "edit.png")
    run.finish(stage, stage.resolve(run.given(params)))

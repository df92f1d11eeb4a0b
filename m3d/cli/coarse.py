"""`m3d coarse PROMPT`: optimize a neural field for a prompt (the first half of Magic3D)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.guidance import guidance_options
from m3d.cli.io import output_options
from m3d.cli.options import config_options, preset_option, seed_option, stage_prior_options
from m3d.cli.runs import run_options
from m3d.stages.config import CoarseConfig

OPTIONS = ("iters", "batch", "resolution", "guidance_scale", "restarts", "keep_collapsed")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Prompt to a coarse neural field.")
@click.argument("prompt", required=False)
@stage_prior_options("pixel", "latent")
@preset_option
@config_options(CoarseConfig, OPTIONS)
@guidance_options(CoarseConfig)
@seed_option(default=None, help="Random seed [default: 0].")
@run_options("coarse.png")
@output_options
@verbosity_options
def coarse(**params) -> None:
    """Optimize a hash-grid neural field so that its renders match PROMPT (SDS).

    Writes a `field` checkpoint to OUTPUT (stdout by default) for `m3d refine`, `m3d extract`
    or `m3d export`. With the builtin prior, PROMPT is a builtin-world caption (docs/world.md).
    --style and --reference guide the views with images too, for a prior that reads them
    (docs/style.md).

    \b
    Examples:
      m3d coarse "a red cube" -o cube.field.m3d
      m3d coarse "a blue torus" --iters 200 --seed 3 --preview previews/ > torus.field.m3d
      m3d coarse "a red cube" -o cube.field.m3d --save-every 50
      m3d coarse --resume cube.field.m3d -o cube.field.m3d --overwrite
      m3d coarse "a cube" --prior styled.prior --style red-torus.png -o cube.field.m3d
      m3d coarse "a mug" --prior styled.prior --reference front=f.png --reference back=b.png
    """
    from m3d.cli.runs import Run
    from m3d.stages import coarse as stage

    run = Run.prepare("coarse", params, "coarse.png")
    run.finish(stage, stage.resolve(run.given(params)))

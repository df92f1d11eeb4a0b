"""`m3d refine`: optimize a DMTet mesh with a latent prior (the second half of Magic3D)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.guidance import guidance_options
from m3d.cli.io import input_argument, output_options
from m3d.cli.options import (
    EXTRACT_OPTIONS,
    SCORED,
    config_options,
    preset_option,
    seed_option,
    stage_prior_options,
)
from m3d.cli.runs import pixel_prior_option, run_options
from m3d.stages.config import ExtractConfig, RefineConfig

OPTIONS = (*SCORED, "score", "texture_lr", "textureless_prob", "random_background")
AS = click.Choice(["mesh", "field"])


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Refine a mesh with a latent prior.")
@input_argument
@click.option("--prompt", default=None, help="What to refine towards [default: the input's].")
@click.option(
    "--as",
    "as_kind",
    type=AS,
    default="mesh",
    help="mesh [default], or field: fine-tune a field (m3d edit).",
)
@stage_prior_options("latent")
@pixel_prior_option
@preset_option
@config_options(RefineConfig, OPTIONS)
@guidance_options(RefineConfig)
@seed_option(default=None, help="Random seed [default: the input's].")
@config_options(ExtractConfig, EXTRACT_OPTIONS, {"threshold": "auto|X"})
@run_options("refine.png")
@output_options
@verbosity_options
def refine(as_kind, **params) -> None:
    """Optimize the mesh of INPUT (stdin by default) so that its renders match the prompt.

    INPUT is a dmtet checkpoint from `m3d extract` (or an earlier refine), or a field checkpoint
    from `m3d coarse`, which is extracted first (--grid, --threshold). The mesh is rendered in
    close-ups at high resolution and scored by a latent prior (and by the pixel prior that comes
    with it, --pixel-prior); the SDF, the vertex offsets and the volume texture are optimized.
    Writes a dmtet checkpoint to OUTPUT (stdout by default); with --as field, a field INPUT is
    fine-tuned itself (the paper's fine NeRF: `m3d edit` with the input's prompt) and a field
    checkpoint is written.

    \b
    Examples:
      m3d coarse "a red cube" | m3d refine > cube.mesh.m3d
      m3d extract cube.field.m3d | m3d refine --prompt "a red cube with white stripes" -o s.m3d
      m3d refine cube.field.m3d -o cube.mesh.m3d --save-every 50 --preview previews/
      m3d refine --resume cube.mesh.m3d -o cube.mesh.m3d --overwrite
      m3d refine cube.field.m3d --as field -o cube.fine.field.m3d
      m3d refine cube.field.m3d --prior diffusers:sd15#ip-adapter=ipa --style s.png -o c.m3d
    """
    from m3d.cli.runs import Run
    from m3d.stages import refine as stage

    run = Run.prepare("refine", params, "refine.png")
    run.finish(stage, stage.resolve(run.given(params), as_field=as_kind == "field"))

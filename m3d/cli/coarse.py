"""`m3d coarse PROMPT`: optimize a neural field for a prompt (the first half of Magic3D)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import output_options
from m3d.cli.options import config_options, given, preset_option, seed_option, stage_prior_options
from m3d.cli.runs import run_options
from m3d.stages.config import CoarseConfig

OPTIONS = ("iters", "batch", "resolution", "guidance_scale", "restarts")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Prompt to a coarse neural field.")
@click.argument("prompt", required=False)
@stage_prior_options("pixel", "latent")
@preset_option
@config_options(CoarseConfig, OPTIONS)
@seed_option(default=None, help="Random seed [default: 0].")
@run_options("coarse.png")
@output_options
@verbosity_options
def coarse(prompt, prior_value, preset, seed, negative_prompt, preview_dir, save_every,
           resume_path, output_path, overwrite, **values) -> None:  # fmt: skip
    """Optimize a hash-grid neural field so that its renders match PROMPT (SDS).

    Writes a `field` checkpoint to OUTPUT (stdout by default) for `m3d refine`, `m3d extract`
    or `m3d export`. With the builtin prior, PROMPT is a builtin-world caption (docs/world.md).

    \b
    Examples:
      m3d coarse "a red cube" -o cube.field.m3d
      m3d coarse "a blue torus" --iters 200 --seed 3 --preview previews/ > torus.field.m3d
      m3d coarse "a red cube" -o cube.field.m3d --save-every 50
      m3d coarse --resume cube.field.m3d -o cube.field.m3d --overwrite
    """
    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.cli.progress import command_progress
    from m3d.cli.runs import RunOutput, check_run_outputs, run_config, stage_prior, write_result

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    preview = check_run_outputs(output, save_every, preview_dir, "coarse.png")
    from m3d.priors.load import resume_prior
    from m3d.stages import coarse as stage

    device = resolve_device()
    resume = resume_path and read_checkpoint(resume_path, ("field",), needed_by="--resume")
    cfg = run_config(stage, resume or None, resume_path, preset, device, given(values, OPTIONS),
                     seed=seed, negative_prompt=negative_prompt)  # fmt: skip
    if resume:
        recorded = resume.manifest.prior
        prior_value = resume_prior(recorded, prior_value, resumed_space(recorded, "pixel"))
    prior, ref = stage_prior(prior_value, "pixel", device)
    output = RunOutput(output, save_every)
    with command_progress("coarse") as progress:
        result = stage.run(
            prompt, cfg, prior, progress=progress, resume=resume or None,
            on_save=output.on_save, save_every=output.save_every, seed=seed or 0,
            negative_prompt=negative_prompt or "", prior_ref=ref, prior_name=prior_value,
            device=str(device), source=resume_path or "<stdin>",
        )  # fmt: skip
    write_result(result, output, preview, size=96)


def resumed_space(recorded, default: str) -> str:
    """The space of the builtin prior a resumed run records, else `default` (coarse and edit
    take a prior of either space)."""
    ids = {"builtin:pixel": "pixel", "builtin:latent": "latent"}
    return ids.get(recorded.id, default) if recorded is not None else default

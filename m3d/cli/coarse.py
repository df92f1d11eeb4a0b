"""`m3d coarse PROMPT`: optimize a neural field for a prompt (the first half of Magic3D)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import output_options
from m3d.cli.options import config_options, given, preset_option, seed_option
from m3d.cli.runs import run_options
from m3d.stages.config import CoarseConfig

OPTIONS = ("iters", "batch", "resolution", "guidance_scale")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Prompt to a coarse neural field.")
@click.argument("prompt", required=False)
@click.option("--prior", "prior_value", default=None, metavar="PRIOR",
              help="builtin (default: the builtin pixel prior), a prior file, onnx:DIR or "
              "diffusers:PATH.")  # fmt: skip
@preset_option
@config_options(CoarseConfig, OPTIONS)
@seed_option()
@click.option("--negative-prompt", default="", help="What the views should not look like.")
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
    from m3d.cli.runs import check_run_outputs, saver, stage_prior, write_result

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    preview = check_run_outputs(output, save_every, preview_dir, "coarse.png")
    from m3d.priors.load import resume_prior
    from m3d.stages import coarse as stage
    from m3d.stages.config import default_preset, override, preset_config

    device, resume = resolve_device(), None
    if resume_path:
        resume = read_checkpoint(resume_path, ("field",), needed_by="--resume")
        cfg = override(stage.recorded_config(resume, resume_path), given(values, OPTIONS))
        prior_value = resume_prior(resume.manifest.prior, prior_value, "pixel")
    else:
        cfg = preset_config(preset or default_preset(device.type), "coarse")
        cfg = override(cfg, given(values, OPTIONS))
    prior, ref = stage_prior(prior_value, "pixel", device)
    with command_progress("coarse") as progress:
        result = stage.run(
            prompt, cfg, prior, progress=progress, resume=resume,
            on_save=saver(output, save_every), save_every=save_every or 0, seed=seed,
            negative_prompt=negative_prompt, prior_ref=ref, prior_name=prior_value,
            device=str(device), source=resume_path or "<stdin>",
        )  # fmt: skip
    write_result(result, output, save_every, preview, size=96)

"""`m3d edit FIELD --prompt NEW`: fine-tune a field towards a new prompt (paper §6)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import input_argument, output_options
from m3d.cli.options import config_options, given, preset_option, seed_option, stage_prior_options
from m3d.cli.runs import pixel_prior_option, run_options
from m3d.stages.config import EditConfig

# The scoring options edit and refine share (refine --as field takes them as edit's).
SCORED = ("iters", "batch", "resolution", "guidance_scale", "pixel_weight", "pixel_guidance_scale")
OPTIONS = (*SCORED, "keep_geometry")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Edit a field with a new prompt.")
@input_argument
@click.option("--prompt", default=None, help="The new prompt (required for a new edit).")
@stage_prior_options("latent", "pixel")
@pixel_prior_option
@preset_option
@config_options(EditConfig, OPTIONS)
@seed_option(default=None, help="Random seed [default: the input's].")
@run_options("edit.png")
@output_options
@verbosity_options
def edit(input_path, prompt, negative_prompt, prior_value, pixel_value, preset, seed, preview_dir,
         save_every, resume_path, output_path, overwrite, **values) -> None:  # fmt: skip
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
    """
    from m3d.cli.coarse import resumed_space
    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.cli.progress import command_progress
    from m3d.cli.runs import (
        RunOutput,
        check_run_outputs,
        run_config,
        stage_pixel_prior,
        stage_prior,
        write_result,
    )
    from m3d.errors import InputError

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    preview = check_run_outputs(output, save_every, preview_dir, "edit.png")
    if resume_path and input_path:
        raise InputError("give INPUT or --resume CKPT, not both")
    from m3d.priors.load import resume_prior
    from m3d.stages import edit as stage

    device, checkpoint = resolve_device(), None
    resume = resume_path and read_checkpoint(resume_path, ("field",), needed_by="--resume")
    cfg = run_config(stage, resume or None, resume_path, preset, device, given(values, OPTIONS),
                     seed=seed, negative_prompt=negative_prompt)  # fmt: skip
    if resume:
        recorded = resume.manifest.prior
        prior_value = resume_prior(recorded, prior_value, resumed_space(recorded, "latent"))
    else:
        checkpoint = read_checkpoint(input_path, ("field", "dmtet"), needed_by="edit")
    prior, ref = stage_prior(prior_value, "latent", device)
    weight, resumed = values.get("pixel_weight"), bool(resume)
    pixel, pixel_name = stage_pixel_prior(pixel_value, prior_value, prior, cfg, weight, device,
                                          resumed)  # fmt: skip
    output, source = RunOutput(output, save_every), resume_path or input_path or "<stdin>"
    with command_progress("edit") as progress:
        result = stage.run(
            checkpoint, cfg, prior, prompt=prompt, negative_prompt=negative_prompt,
            progress=progress, resume=resume or None, on_save=output.on_save,
            save_every=output.save_every, seed=seed, prior_ref=ref, prior_name=prior_value,
            pixel_prior=pixel, pixel_prior_name=pixel_name, device=str(device), source=source,
        )  # fmt: skip
    write_result(result, output, preview, size=96)

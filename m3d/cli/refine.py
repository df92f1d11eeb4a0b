"""`m3d refine`: optimize a DMTet mesh with a latent prior (the second half of Magic3D)."""

from dataclasses import fields

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.edit import SCORED
from m3d.cli.extract import EXTRACT_OPTIONS
from m3d.cli.io import input_argument, output_options
from m3d.cli.options import config_options, given, preset_option, seed_option, stage_prior_options
from m3d.cli.runs import pixel_prior_option, run_options
from m3d.stages.config import EditConfig, ExtractConfig, RefineConfig

OPTIONS = (*SCORED, "score", "texture_lr", "textureless_prob", "random_background")


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Refine a mesh with a latent prior.")
@input_argument
@click.option("--prompt", default=None, help="What to refine towards [default: the input's].")
@click.option("--as", "as_kind", type=click.Choice(["mesh", "field"]), default="mesh",
              help="mesh [default], or field: fine-tune a field (m3d edit).")  # fmt: skip
@stage_prior_options("latent")
@pixel_prior_option
@preset_option
@config_options(RefineConfig, OPTIONS)
@seed_option(default=None, help="Random seed [default: the input's].")
@config_options(ExtractConfig, EXTRACT_OPTIONS, {"threshold": "auto|X"})
@run_options("refine.png")
@output_options
@verbosity_options
def refine(input_path, prompt, as_kind, negative_prompt, prior_value, pixel_value, preset, seed,
           preview_dir, save_every, resume_path, output_path, overwrite,
           **values) -> None:  # fmt: skip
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
    """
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
    from m3d.stages.sds_loop import check_prior

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    preview = check_run_outputs(output, save_every, preview_dir, "refine.png")
    if resume_path and input_path:
        raise InputError("give INPUT or --resume CKPT, not both")
    from m3d.priors.load import resume_prior
    from m3d.stages import edit
    from m3d.stages import refine as mesh
    from m3d.stages.config import default_preset, override, preset_config

    stage, kinds = (edit, ("field",)) if as_kind == "field" else (mesh, ("dmtet",))
    field_options = {f.name for f in fields(EditConfig)}
    mesh_only = [k for k in OPTIONS if values.get(k) is not None and k not in field_options]
    if stage is edit and mesh_only:
        option = "--" + mesh_only[0].replace("_", "-")
        raise InputError(f"{option}: a mesh refine's setting; --as field fine-tunes a field")

    device, checkpoint, extract = resolve_device(), None, None
    resume = resume_path and read_checkpoint(resume_path, kinds, needed_by="--resume")
    grid_options = given(values, EXTRACT_OPTIONS)
    cfg = run_config(stage, resume or None, resume_path, preset, device, given(values, OPTIONS),
                     seed=seed, negative_prompt=negative_prompt, **grid_options)  # fmt: skip
    if resume:
        prior_value = resume_prior(resume.manifest.prior, prior_value, "latent")
    else:
        checkpoint = read_checkpoint(input_path, ("field", "dmtet"), needed_by="refine")
        grid_options = {k: v for k, v in grid_options.items() if v is not None}
        if checkpoint.manifest.kind == "field" and stage is mesh or grid_options:
            preset = preset or default_preset(device.type)
            extract = override(preset_config(preset, "extract"), grid_options)
    prior, ref = stage_prior(prior_value, "latent", device)
    if stage is mesh:  # a pixel --prior is refused as refine's, before its pixel prior's
        check_prior(prior, "latent", "refine", prior_value)
    weight, resumed = values.get("pixel_weight"), bool(resume)
    pixel, pixel_name = stage_pixel_prior(pixel_value, prior_value, prior, cfg, weight, device,
                                          resumed)  # fmt: skip
    output, source = RunOutput(output, save_every), resume_path or input_path or "<stdin>"
    with command_progress("refine") as progress:
        result = (edit.refine_field if stage is edit else mesh.run)(
            checkpoint, cfg, prior, progress=progress, resume=resume or None,
            on_save=output.on_save, save_every=output.save_every, extract=extract,
            prompt=prompt, negative_prompt=negative_prompt, seed=seed, prior_ref=ref,
            prior_name=prior_value, pixel_prior=pixel, pixel_prior_name=pixel_name,
            device=str(device), source=source,
        )  # fmt: skip
    write_result(result, output, preview, size=128)

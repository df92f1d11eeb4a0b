"""`m3d refine`: optimize a DMTet mesh with a latent prior (the second half of Magic3D)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.extract import extract_options
from m3d.cli.io import input_argument, output_options
from m3d.cli.runs import run_options


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Refine a mesh with a latent prior.")
@input_argument
@click.option("--prompt", default=None, help="What to refine towards [default: the input's].")
@click.option("--negative-prompt", default=None, help="What the views should not look like.")
@click.option(
    "--prior",
    "prior_value",
    default=None,
    metavar="PRIOR",
    help="builtin (default: the builtin latent prior) or a prior file.",
)
@click.option("--preset", default=None, help="paper or cpu [default: cpu, paper on CUDA].")
@click.option("--iters", type=click.IntRange(1), default=None, help="Iterations.")
@click.option("--batch", type=click.IntRange(1), default=None, help="Views per iteration.")
@click.option("--resolution", type=click.IntRange(16, 2048), default=None, help="Render size.")
@click.option("--seed", type=int, default=None, help="Random seed [default: the input's].")
@click.option("--guidance-scale", type=float, default=None, help="Classifier-free guidance.")
@extract_options
@run_options("refine.png")
@output_options
@verbosity_options
def refine(
    input_path,
    prompt,
    negative_prompt,
    prior_value,
    preset,
    iters,
    batch,
    resolution,
    seed,
    guidance_scale,
    grid,
    threshold,
    preview_dir,
    save_every,
    resume_path,
    output_path,
    overwrite,
) -> None:
    """Optimize the mesh of INPUT (stdin by default) so that its renders match the prompt.

    INPUT is a dmtet checkpoint from `m3d extract` (or an earlier refine), or a field checkpoint
    from `m3d coarse`, which is extracted first (--grid, --threshold). The mesh is rendered in
    close-ups at high resolution and scored by a latent prior; the SDF, the vertex offsets and
    the volume texture are optimized. Writes a dmtet checkpoint to OUTPUT (stdout by default).

    \b
    Examples:
      m3d coarse "a red cube" | m3d refine > cube.mesh.m3d
      m3d extract cube.field.m3d | m3d refine --prompt "a red cube with white stripes" -o s.m3d
      m3d refine cube.field.m3d -o cube.mesh.m3d --save-every 50 --preview previews/
      m3d refine --resume cube.mesh.m3d -o cube.mesh.m3d --overwrite
    """
    from pathlib import Path

    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.cli.runs import check_run_outputs, guidance_for, optimize_and_write
    from m3d.errors import InputError

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    check_run_outputs(output, save_every, preview_dir)
    if resume_path and input_path:
        raise InputError("give INPUT or --resume CKPT, not both")
    from m3d.priors.load import load_prior, prior_ref
    from m3d.stages import refine as stage
    from m3d.stages.config import default_preset, override, preset_config

    device = resolve_device()
    preset = preset or default_preset(device.type)
    if resume_path:
        checkpoint = read_checkpoint(resume_path, ("dmtet",), needed_by="--resume")
        if prompt and prompt != checkpoint.manifest.prompt:
            raise InputError(
                f"--resume {resume_path}: the run is for {checkpoint.manifest.prompt!r}, not "
                f"{prompt!r}; leave --prompt out to continue it"
            )
        run = stage.resume_run(checkpoint, resume_path, str(device), iters)
        prior_value = prior_value or (run.prior_ref.id if run.prior_ref else None)
    else:
        source = input_path or "<stdin>"
        checkpoint = read_checkpoint(input_path, ("field", "dmtet"), needed_by="refine")
        if checkpoint.manifest.kind == "field":
            from m3d.cli.extract import extract_config
            from m3d.stages.extract import extract

            checkpoint = extract(
                checkpoint, source, extract_config(preset, grid, threshold, device.type)
            )
        elif grid is not None or threshold is not None:
            raise InputError(
                f"{source}: is already a dmtet checkpoint; --grid and --threshold apply to a "
                "field checkpoint"
            )
    prior, _ = load_prior(prior_value, "latent", str(device))
    if prior.space != "latent":
        raise InputError(f"--prior {prior_value}: refine needs a latent prior, not a pixel one")
    if not resume_path:
        the_prompt = prompt or checkpoint.manifest.prompt
        negative = (
            checkpoint.manifest.negative_prompt if negative_prompt is None else negative_prompt
        )
        if not the_prompt:
            raise InputError(f"{source}: the checkpoint has no prompt; pass --prompt")
        prior.encode_prompts([the_prompt], [negative])  # unknown words fail now, not later
        cfg = preset_config(preset, "refine")
        cfg = override(cfg, {"iters": iters, "batch": batch, "resolution": resolution,
                             "guidance_scale": guidance_for(guidance_scale, prior)})  # fmt: skip
        seed = (checkpoint.manifest.seed or 0) if seed is None else seed
        ref = prior_ref(prior_value, "latent")
        run = stage.start_run(checkpoint, source, cfg, seed, ref, str(device), the_prompt, negative)

    def preview() -> None:
        from m3d.stages.preview import mesh_turntable

        mesh_turntable(run.model, Path(preview_dir) / "refine.png")

    optimize_and_write(
        stage, run, prior, output, save_every, "refine", preview if preview_dir else None
    )

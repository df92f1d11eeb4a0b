"""`m3d coarse PROMPT`: optimize a neural field for a prompt (the first half of Magic3D)."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import output_options
from m3d.cli.runs import run_options


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Prompt to a coarse neural field.")
@click.argument("prompt", required=False)
@click.option(
    "--prior",
    "prior_value",
    default=None,
    metavar="PRIOR",
    help="builtin (default: the builtin pixel prior) or a prior file.",
)
@click.option("--preset", default=None, help="paper or cpu [default: cpu, paper on CUDA].")
@click.option("--iters", type=click.IntRange(1), default=None, help="Iterations.")
@click.option("--batch", type=click.IntRange(1), default=None, help="Views per iteration.")
@click.option("--resolution", type=click.IntRange(8, 1024), default=None, help="Render size.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--negative-prompt", default="", help="What the views should not look like.")
@click.option("--guidance-scale", type=float, default=None, help="Classifier-free guidance.")
@run_options("coarse.png")
@output_options
@verbosity_options
def coarse(
    prompt,
    prior_value,
    preset,
    iters,
    batch,
    resolution,
    seed,
    negative_prompt,
    guidance_scale,
    preview_dir,
    save_every,
    resume_path,
    output_path,
    overwrite,
) -> None:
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
    from pathlib import Path

    from m3d.cli.common import resolve_device
    from m3d.cli.io import Output, read_checkpoint
    from m3d.cli.runs import check_run_outputs, guidance_for, optimize_and_write
    from m3d.errors import InputError

    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    check_run_outputs(output, save_every, preview_dir)
    from m3d.priors.load import load_prior, prior_ref
    from m3d.stages import coarse as stage
    from m3d.stages.config import default_preset, override, preset_config

    device = resolve_device()
    if resume_path:
        checkpoint = read_checkpoint(resume_path, ("field",), needed_by="--resume")
        if prompt and prompt != checkpoint.manifest.prompt:
            raise InputError(
                f"--resume {resume_path}: the run is for {checkpoint.manifest.prompt!r}, not "
                f"{prompt!r}; leave PROMPT out to continue it"
            )
        run = stage.resume_run(checkpoint, resume_path, str(device), iters)
        prior_value = prior_value or (run.prior_ref.id if run.prior_ref else None)
    elif not prompt:
        raise InputError("give a PROMPT, or --resume CKPT to continue a run")
    prior, _ = load_prior(prior_value, "pixel", str(device))
    if prior.space != "pixel":
        raise InputError(f"--prior {prior_value}: coarse needs a pixel prior, not a latent one")
    if not resume_path:
        prior.encode_prompts([prompt], [negative_prompt])  # unknown words fail now, not later
        cfg = preset_config(preset or default_preset(device.type), "coarse")
        cfg = override(cfg, {"iters": iters, "batch": batch, "resolution": resolution,
                             "guidance_scale": guidance_for(guidance_scale, prior)})  # fmt: skip
        ref = prior_ref(prior_value, "pixel")
        run = stage.start_run(prompt, cfg, seed, ref, str(device), negative_prompt)

    def preview() -> None:
        from m3d.stages.preview import field_turntable

        field_turntable(run, Path(preview_dir) / "coarse.png")

    optimize_and_write(
        stage, run, prior, output, save_every, "coarse", preview if preview_dir else None
    )

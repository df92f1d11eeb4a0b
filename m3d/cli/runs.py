"""What the optimizing commands (`coarse`, `refine`) share: the --preview, --save-every and
--resume options, their up-front checks, and the loop that saves as it goes and on interruption.
"""

from pathlib import Path

import click


def run_options(preview_file: str):
    """--preview DIR (writes DIR/`preview_file`), --save-every N and --resume CKPT."""

    def decorate(f):
        f = click.option(
            "--resume",
            "resume_path",
            default=None,
            metavar="CKPT",
            help="Continue the run saved in CKPT (with --iters: up to that many).",
        )(f)
        f = click.option(
            "--save-every",
            type=click.IntRange(1),
            default=None,
            metavar="N",
            help="Write a resumable checkpoint to OUTPUT every N iterations and on Ctrl-C.",
        )(f)
        return click.option(
            "--preview",
            "preview_dir",
            default=None,
            metavar="DIR",
            help=f"Also write a turntable of the result as DIR/{preview_file}.",
        )(f)

    return decorate


def check_run_outputs(output, save_every: int | None, preview_dir: str | None) -> None:
    """Refuse now, not after the run, what its outputs could not do."""
    from m3d.errors import InputError

    if save_every and output.path is None:
        raise InputError("--save-every writes the checkpoint to OUTPUT: give -o PATH")
    if preview_dir and not Path(preview_dir).is_dir():
        raise InputError(f"--preview {preview_dir}: no such folder; create it first")


def optimize_and_write(
    stage, run, prior, output, save_every: int | None, name: str, preview=None
) -> None:
    """Run `stage.optimize`, saving a resumable checkpoint to `output` every `save_every`
    iterations and when interrupted (Ctrl-C, SIGTERM); then call `preview()`, if given, and
    write the result (with optimizer state when the run saves as it goes)."""
    from dataclasses import replace

    from m3d.cli.common import Terminated, kept_on_interrupt
    from m3d.cli.progress import command_progress
    from m3d.formats.checkpoint import checkpoint_to_bytes

    def save(current) -> None:
        nonlocal output
        output.write(checkpoint_to_bytes(current.checkpoint(with_optimizer=True)))
        output = replace(output, overwrite=True)  # the run's own file from now on

    with command_progress(name) as progress:
        try:
            stage.optimize(run, prior, progress, on_save=save, save_every=save_every or 0)
        except (KeyboardInterrupt, Terminated):
            if save_every:
                save(run)  # keep the work so far; --resume continues it
                kept_on_interrupt(
                    f"saved {output.name} at iteration {run.iteration}; continue it with "
                    f"--resume {output.name}"
                )
            raise
    if preview is not None:
        preview()
    output.write(checkpoint_to_bytes(run.checkpoint(with_optimizer=bool(save_every))))


def guidance_for(value: float | None, prior) -> float | None:
    """--guidance-scale, else a real model's known-good scale (None: the preset's)."""
    return value if value is not None else getattr(prior, "guidance_scale", None)

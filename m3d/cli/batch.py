"""`m3d batch JOBS -o OUTDIR`: many assets from a job file, and `m3d batch report OUTDIR`."""

import signal

import click

from m3d.cli.batch_report import report
from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.options import config_options
from m3d.stages.config import BatchConfig

OUTDIR = click.Path(file_okay=False)
RAY = {"flag_value": "local", "default": None, "metavar": "[ADDRESS]", "is_flag": False}
RAY["help"] = "Run each job as a Ray task: on the cluster at ADDRESS, or a local Ray."


class _DefaultRun(click.Group):
    """`m3d batch JOBS ...` is `m3d batch run JOBS ...`."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("-h", "--help"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


@click.group(cls=_DefaultRun, context_settings=CONTEXT_SETTINGS, short_help="Make many assets.")
def batch() -> None:
    """Make a batch of assets, or a prompt sweep, from a job file (docs/batch.md).

    `m3d batch JOBS -o OUTDIR` is `m3d batch run JOBS -o OUTDIR`.

    \b
    Examples:
      m3d batch prompts.txt -o assets/
      m3d batch sweep.toml -o sweep/ --jobs 2
      m3d batch jobs.jsonl -o assets/ --ray --cpus 2
      m3d batch report assets/
    """


@batch.command("run", context_settings=CONTEXT_SETTINGS, short_help="Make every job of JOBS.")
@click.argument("jobs_file", metavar="JOBS", type=click.Path(dir_okay=False))
@click.option("-o", "--output", "outdir", required=True, type=OUTDIR, help="Folder of the jobs.")
@click.option("--ray", **RAY)
@config_options(BatchConfig, ("jobs", "cpus", "gpus", "shared", "max_jobs"))
@click.option("--force", is_flag=True, help="Run every job again, even those done.")
@click.option("--dry-run", is_flag=True, help="Check JOBS and say what it makes; run nothing.")
@verbosity_options
def run_batch(jobs_file, outdir, ray, force, dry_run, **options) -> int:
    """Make every job of JOBS into OUTDIR/JOB-ID/ (checkpoints, files, turntable, scores, log),
    then OUTDIR/results.jsonl and OUTDIR/index.html.

    JOBS holds a prompt a line, or JSON lines (.jsonl) or TOML (.toml) jobs with their settings,
    sweeps and edits of a shared base (docs/batch.md); it is checked whole, and the number of
    jobs it makes said, before any work (--dry-run: only that). Jobs done are skipped,
    interrupted ones resume from their last save, a failed one does not stop the others; one
    batch at a time runs in OUTDIR. Exit code 0 when every job is done, 1 when any is not, 2
    for a bad job file or a folder another batch holds.

    \b
    Examples:
      m3d batch prompts.txt -o assets/ --jobs 2
      m3d batch sweep.toml -o sweep/ --dry-run
      m3d batch jobs.jsonl -o assets/ --ray 10.0.0.1:6379 --cpus 4 --gpus 1
    """
    from functools import partial
    from pathlib import Path

    from m3d.batch.driver import Where, announced, planned, run_batch
    from m3d.batch.jobs import read_jobs
    from m3d.cli.common import kept_on_interrupt
    from m3d.cli.progress import command_progress
    from m3d.errors import Terminated
    from m3d.stages.config import override

    where = Where(override(BatchConfig(), options), ray).check()
    jobs, out = read_jobs(Path(jobs_file), where.cfg.max_jobs), Path(outdir)
    plan = partial(planned, jobs_file, jobs, out, force)
    with command_progress("batch", unit="job") as progress:
        if dry_run:
            progress.note(f"batch: {plan()}")
            return 0
        outcome = run_batch(jobs, out, where, force, announced(progress, len(jobs), plan))
        progress.note(outcome.summary(len(jobs)))
    done = outcome.count("done")
    if outcome.stopped:
        kept_on_interrupt(f"{done} finished jobs are kept in {out}; run again to resume the rest")
        raise Terminated() if outcome.stopped[0] == signal.SIGTERM else KeyboardInterrupt()
    return 1 if done < len(jobs) else 0


batch.add_command(report)

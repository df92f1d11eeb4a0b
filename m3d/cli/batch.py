"""`m3d batch JOBS -o OUTDIR`: many assets from a job file, and `m3d batch report OUTDIR`."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options

# Options a job's stage table may not set: the batch sets them for every job.
RESERVED = {
    "input_path", "output_path", "overwrite", "resume_path", "save_every", "preview_dir",
    "prior_value",
    "negative_prompt", "seed", "preset", "prompt", "verbose", "quiet", "device", "name",
    "against", "as_kind",
}  # fmt: skip


class _DefaultRun(click.Group):
    """`m3d batch JOBS ...` is `m3d batch run JOBS ...`."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("-h", "--help"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


@click.group(cls=_DefaultRun, context_settings=CONTEXT_SETTINGS,
             short_help="Make many assets from a job file.")  # fmt: skip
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
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False),
              help="Folder of the jobs' folders, results.jsonl and index.html.")  # fmt: skip
@click.option("--jobs", "parallel", type=click.IntRange(1, 256), default=1, show_default=True,
              help="Jobs at a time on this machine (its cores divided among them).")  # fmt: skip
@click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None,
              metavar="[ADDRESS]",
              help="Run each job as a Ray task: on the cluster at ADDRESS, or a local Ray.",
              )  # fmt: skip
@click.option("--cpus", type=click.FloatRange(0.5), default=1.0, show_default=True,
              help="With --ray: CPUs each job asks for.")  # fmt: skip
@click.option("--gpus", type=click.FloatRange(0), default=0.0, show_default=True,
              help="With --ray: GPUs each job asks for.")  # fmt: skip
@click.option("--shared", is_flag=True,
              help="With --ray: OUTDIR is one path on all nodes; workers write there.")  # fmt: skip
@click.option("--force", is_flag=True, help="Run every job again, even those done.")
@verbosity_options
def run_batch(jobs_file, outdir, parallel, ray_address, cpus, gpus, shared, force) -> int:
    """Make every job of JOBS into OUTDIR/JOB-ID/: stage checkpoints, exported files, a
    turntable, m3d eval scores (for builtin-world captions), its log and timing; then
    OUTDIR/results.jsonl and OUTDIR/index.html.

    JOBS is a text file with one prompt a line, or JSON lines (.jsonl) or TOML (.toml) with
    each job's prompt, seed, preset, priors, stage options and formats, prompt templates
    swept over variables, and edits of a shared base (docs/batch.md). The whole file is
    checked before any work. Jobs already done are skipped and interrupted ones resume from
    their last save; a failed job does not stop the others. Exit code 0 when every job is
    done, 1 when any failed, 2 for a bad job file.

    \b
    Examples:
      m3d batch prompts.txt -o assets/
      m3d batch sweep.toml -o sweep/ --jobs 2
      m3d batch jobs.jsonl -o assets/ --ray 10.0.0.1:6379 --cpus 4 --gpus 1
    """
    import signal
    from pathlib import Path

    from m3d.batch.executors import Batch, run_local, run_ray
    from m3d.batch.jobs import read_jobs
    from m3d.batch.report import write_report
    from m3d.cli.common import kept_on_interrupt
    from m3d.errors import InputError

    if ray_address is None and (shared or gpus or cpus != 1.0):
        raise InputError("--cpus, --gpus and --shared are for --ray")
    if ray_address is not None and parallel != 1:
        raise InputError("--jobs is for this machine; with --ray, the cluster's CPUs and each "
                         "job's --cpus decide how many run at once")  # fmt: skip
    jobs = read_jobs(Path(jobs_file), _stage_options())
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: not a folder")
    out.mkdir(parents=True, exist_ok=True)
    log = _Progress(len(jobs))
    work = Batch(jobs, out, force, log.event)
    stopped: list[int] = []

    def stop(signum, frame) -> None:
        if not stopped:
            log.line("batch: stopping: no new jobs; the running ones save and stop "
                     "(again: stop them at once)")  # fmt: skip
        stopped.append(signum)
        work.stop(at_once=len(stopped) > 1)

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if ray_address is None:
            run_local(work, parallel)
        else:
            run_ray(work, None if ray_address == "local" else ray_address, cpus, gpus, shared)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        log.close()
        write_report(out, [job.id for job in jobs])
    records = work.records.values()
    done = sum(r["status"] == "done" for r in records)
    failed = sum(r["status"] == "failed" for r in records)
    log.line(f"batch: {done} done, {failed} failed, {len(jobs) - done - failed} not run, "
             f"of {len(jobs)}; report: {out / 'index.html'}")  # fmt: skip
    if stopped:
        kept_on_interrupt(f"{done} finished jobs are kept in {out}; run again to resume the rest")
        if stopped[0] == signal.SIGTERM:
            from m3d.stages.loop import Terminated

            raise Terminated()
        raise KeyboardInterrupt()
    return 1 if failed or done < len(jobs) else 0


@batch.command("report", context_settings=CONTEXT_SETTINGS, short_help="Rebuild the report.")
@click.argument("outdir", type=click.Path(file_okay=False, exists=True))
@verbosity_options
def report(outdir) -> None:
    """Rebuild OUTDIR/index.html and OUTDIR/results.jsonl from the jobs' folders.

    \b
    Examples:
      m3d batch report assets/
    """
    from pathlib import Path

    from m3d.batch.report import records, write_report

    results, page = write_report(Path(outdir))
    click.echo(f"batch: {len(records(Path(outdir)))} jobs in {page} and {results}", err=True)


def _stage_options() -> dict[str, dict[str, bool]]:
    """The options a job's table may give each stage, those of its command: by name, whether
    it is an on/off flag."""
    from m3d.cli.main import cli

    return {
        stage: {
            p.name: bool(p.is_flag or p.secondary_opts) for p in cli.commands[stage].params
            if isinstance(p, click.Option) and p.name not in RESERVED
        }
        for stage in ("coarse", "edit", "refine", "export")
    }  # fmt: skip


class _Progress:
    """A bar over jobs with its ETA on a terminal; one plain line per job event otherwise."""

    def __init__(self, total: int) -> None:
        import sys

        from m3d.cli.common import verbosity

        self.quiet = verbosity() < 0
        self.bar = None
        if sys.stderr.isatty() and not self.quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="job", desc="batch", file=sys.stderr)
        self.count, self.total = 0, total

    def event(self, what: str, job, record) -> None:
        if what in ("done", "failed", "skipped"):
            self.count += 1
            if self.bar is not None:
                self.bar.update(1)
        detail = ""
        if record is not None and what == "failed":
            detail = f": {record.get('error')}"
        elif record is not None:
            detail = f" ({record.get('total_s', 0):.0f} s)"
        self.line(f"batch: [{self.count}/{self.total}] {what} {job.id}{detail}")

    def line(self, text: str) -> None:
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            click.echo(text, err=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

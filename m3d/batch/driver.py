"""A batch as a whole: where its jobs run, how Ctrl-C and SIGTERM stop it, and its report.

One batch at a time holds OUTDIR (m3d.batch.lock). The first Ctrl-C or SIGTERM starts no new
job and asks the running ones to save and stop; a second stops them at once. What was done
stays in OUTDIR, and the report is written whatever happened (m3d.batch.report).
"""

import logging
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from m3d.batch.cluster import check_reachable, parse_address
from m3d.batch.executors import Batch, Event, run_local, run_ray
from m3d.batch.jobs import Job
from m3d.batch.lock import holding
from m3d.batch.records import finished
from m3d.batch.report import write_report
from m3d.errors import InputError
from m3d.stages.config import RAY_CONNECT_S, BatchConfig, check
from m3d.stages.progress import ProgressEvent, ProgressReporter

log = logging.getLogger("m3d")


@dataclass(frozen=True)
class Where:
    """Where a batch's jobs run: as `cfg` says on this machine, or as Ray tasks (`ray`: a
    cluster's address, or "local")."""

    cfg: BatchConfig = BatchConfig()
    ray: str | None = None

    def check(self) -> "Where":
        cfg, default = check(self.cfg), BatchConfig()
        ray_only = (cfg.shared, cfg.gpus, cfg.cpus) != (default.shared, default.gpus, default.cpus)
        if self.ray is None and ray_only:
            raise InputError("--cpus, --gpus and --shared are for --ray")
        if self.ray is not None and cfg.jobs != default.jobs:
            raise InputError(
                "--jobs is for this machine; with --ray, the cluster's CPUs and each job's "
                "--cpus decide how many run at once"
            )
        if self.ray is not None:
            if self.ray != "local":
                parse_address(self.ray)
            try:
                import ray  # noqa: F401 (an optional dependency: said before any work)
            except ImportError:
                raise InputError(
                    "--ray needs Ray, which is not installed: pip install 'm3d[ray]'"
                ) from None
        return self


@dataclass
class Outcome:
    """How a batch ended: its jobs' records, and the signals that stopped it (none: it ran to
    the end)."""

    batch: Batch
    stopped: list[int] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.batch.records.values())

    def summary(self, total: int) -> str:
        """'batch: 5 done, 1 failed, 0 not run, of 6; report: OUTDIR/index.html'."""
        done, failed = self.count("done"), self.count("failed")
        counts = f"{done} done, {failed} failed, {total - done - failed} not run, of {total}"
        return f"batch: {counts}; report: {self.batch.outdir / 'index.html'}"


def run_batch(jobs: list[Job], outdir: Path, where: Where, force: bool, event: Event) -> Outcome:
    """Make every job of `jobs` into OUTDIR/JOB-ID/ where `where` says, then the report;
    `event(what, job, record)` hears of each job's start and end, and without a job of the
    batch being "ready" (OUTDIR held, no job started: what is wrong before that is raised) and
    of the first stop ("stopping")."""
    where.check()
    if where.ray not in (None, "local"):
        check_reachable(where.ray, RAY_CONNECT_S)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir}: not a folder")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"{outdir}: cannot be made ({error.strerror}); give another -o") from None
    with holding(outdir):
        return _run(jobs, outdir, where, force, event)


def _run(jobs: list[Job], outdir: Path, where: Where, force: bool, event: Event) -> Outcome:
    event("ready", None, None)
    outcome = Outcome(Batch(jobs, outdir, force, event))

    def stop(signum, frame) -> None:
        if not outcome.stopped:
            event("stopping", None, None)
        outcome.stopped.append(signum)
        outcome.batch.stop(at_once=len(outcome.stopped) > 1)

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        cfg = where.cfg
        if where.ray is None:
            run_local(outcome.batch, cfg.jobs)
        else:
            address = None if where.ray == "local" else where.ray
            run_ray(outcome.batch, address, cfg.cpus, cfg.gpus, cfg.shared)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _, _, left_out = write_report(outdir, [job.id for job in jobs])
        for problem in left_out:
            log.warning("%s", problem)
    return outcome


def planned(jobs_file: str, jobs: list[Job], outdir: Path, force: bool) -> str:
    """What a batch of `jobs` into OUTDIR is about to do: 'jobs.toml: 6 jobs, 2 done before in
    assets, 4 to run'."""
    done = 0 if force else sum(finished(outdir / job.id) is not None for job in jobs)
    before = "every one run again (--force)" if force else f"{done} done before in {outdir}"
    count = f"{len(jobs)} job{'s' if len(jobs) != 1 else ''}"
    return f"{jobs_file}: {count}, {before}, {len(jobs) - done} to run"


def announced(progress: ProgressReporter, total: int, plan: Callable[[], str]) -> Event:
    """The events of a batch of `total` jobs told through `progress` (over the jobs that
    ended): `plan()` once the batch is ready, a line for each job's start and end, and for the
    first stop."""
    ended = []

    def event(what: str, job: Job | None, record: dict | None) -> None:
        if what == "ready":
            progress.note(f"batch: {plan()}")
            return
        if what == "stopping":
            progress.note(
                "batch: stopping: no new jobs; the running ones save and stop (again: stop "
                "them at once)"
            )
            return
        if what in ("done", "failed", "skipped"):
            ended.append(job)
            progress(ProgressEvent(len(ended), total))
        detail = ""
        if record is not None:
            detail = f": {record['error']}" if what == "failed" else f" ({record['total_s']:.0f} s)"
        progress.note(f"batch: [{len(ended)}/{total}] {what} {job.id}{detail}")

    return event

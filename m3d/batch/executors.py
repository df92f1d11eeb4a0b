"""Which jobs of a batch run when, and where: on this machine, or as Ray tasks.

Both executors share the bookkeeping of `Batch`: a job whose folder's job.json says done is
skipped (unless forced, which starts its folder afresh); a job starts once the job it edits is
done, and fails at once when that one failed; `stop()` (Ctrl-C, SIGTERM) starts nothing more
and asks the running commands to save.

- `run_local`: `jobs` at a time in threads, each job's commands with the machine's cores
  divided among them.
- `run_ray`: each job a Ray task asking for `cpus` CPUs and `gpus` GPUs, on the cluster at
  `address` or on a local Ray instance. With `shared` the workers write into OUTDIR themselves
  (it must be the same path on every node); otherwise a worker makes the job in a temporary
  folder and returns its files, which the driver writes into OUTDIR.
"""

import json
import os
import shutil
import signal
import tempfile
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from pathlib import Path

from m3d.batch.jobs import Job
from m3d.batch.pipeline import Interrupted, Processes, run_job

Event = Callable[[str, Job, dict | None], None]  # (what happened, the job, its record)


class Batch:
    """The state of a batch run: records by job name, and what may start next."""

    def __init__(self, jobs: list[Job], outdir: Path, force: bool, event: Event) -> None:
        self.outdir, self.event = outdir, event
        self.records: dict[str, dict] = {}
        self.processes = Processes()
        self.by_name = {job.name: job for job in jobs}
        self.waiting = []
        for job in jobs:
            folder = self.folder(job)
            if force and folder.exists():
                shutil.rmtree(folder)
            record = _finished(folder)
            if record is not None:
                self.records[job.name] = record
                event("skipped", job, record)
            else:
                self.waiting.append(job)

    def folder(self, job: Job) -> Path:
        return self.outdir / job.id

    def base(self, job: Job) -> Path | None:
        return None if job.source is None else self.folder(self.by_name[job.source])

    def ready(self, limit: int | None = None) -> list[Job]:
        """Jobs that may start now, at most `limit`; a job whose base failed is recorded as
        failed."""
        if self.processes.stopping:
            return []
        ready = []
        for job in list(self.waiting):
            if limit is not None and len(ready) >= limit:
                break
            base = self.records.get(job.source) if job.source else None
            if job.source is not None and base is None:
                continue  # its base has not finished yet
            self.waiting.remove(job)
            if base is not None and base["status"] != "done":
                self.failed(job, f"its base job {job.source!r} failed")
            else:
                ready.append(job)
        return ready

    def finish(self, job: Job, record: dict) -> None:
        self.records[job.name] = record
        self.event(record["status"], job, record)

    def stop(self, at_once: bool = False) -> None:
        self.processes.stop(at_once)

    def failed(self, job: Job, error: str) -> None:
        """Record (in its folder too) a job that ended without a record of its own."""
        record = _failed(job, error)
        _write_folder(self.folder(job), {"job.json": json.dumps(record).encode()})
        self.finish(job, record)


def run_local(batch: Batch, jobs: int) -> None:
    """Run the batch's jobs, `jobs` at a time, on this machine."""
    threads = max(1, (os.cpu_count() or 1) // jobs)
    running: dict = {}
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        while True:
            for job in batch.ready(jobs - len(running)):
                batch.event("started", job, None)
                future = pool.submit(
                    run_job, job, batch.folder(job), batch.base(job), batch.processes, threads
                )
                running[future] = job
            if not running:
                return
            done, _ = wait(list(running), timeout=1.0, return_when=FIRST_COMPLETED)
            for future in done:
                job = running.pop(future)
                try:
                    batch.finish(job, future.result())
                except Interrupted:
                    if batch.processes.stopping:
                        batch.event("interrupted", job, None)
                    else:  # a command stopped by a signal from elsewhere
                        batch.failed(job, "a command of the job was interrupted")
                except Exception as error:  # noqa: BLE001 (one job's trouble; the rest go on)
                    batch.failed(job, f"{type(error).__name__}: {error}")


def run_ray(batch: Batch, address: str | None, cpus: float, gpus: float, shared: bool) -> None:
    """Run the batch's jobs as Ray tasks (see the module's docstring)."""
    import ray

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    ray.init(address=address, include_dashboard=False, log_to_driver=False,
             configure_logging=False)  # fmt: skip
    for s, handler in handlers.items():  # ray.init puts its own in place
        signal.signal(s, handler)
    try:
        task = ray.remote(num_cpus=cpus, num_gpus=gpus)(_ray_job)
        threads = max(1, int(cpus))
        running: dict = {}
        while True:
            for job in batch.ready():
                batch.event("started", job, None)
                base = batch.base(job)
                folder = str(batch.folder(job)) if shared else None
                base_files = None if shared or base is None else _read_folder(base)
                ref = task.remote(job, folder, str(base) if shared and base else None,
                                  base_files, threads)  # fmt: skip
                running[ref] = job
            if not running:
                return
            if batch.processes.stopping:
                for ref in running:
                    ray.cancel(ref)
            done, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in done:
                job = running.pop(ref)
                try:
                    record, files = ray.get(ref)
                except (ray.exceptions.RayError, Interrupted) as error:
                    cause = getattr(error, "cause", error)
                    if batch.processes.stopping:
                        batch.event("interrupted", job, None)
                    else:
                        batch.failed(job, f"the Ray task failed: {type(cause).__name__}: {cause}")
                    continue
                if files:
                    _write_folder(batch.folder(job), files)
                batch.finish(job, record)
    finally:
        ray.shutdown()


def _ray_job(job: Job, folder: str | None, base: str | None, base_files, threads: int):
    """A job on a Ray worker: in `folder` (shared storage), or in a temporary folder whose
    files it returns (the base's files given as `base_files`). Its record names the Ray node
    it ran on."""
    import ray

    processes = Processes()
    ran_on = {"ray_node": ray.get_runtime_context().get_node_id()}
    if folder is not None:
        base_folder = Path(base) if base else None
        return run_job(job, Path(folder), base_folder, processes, threads, ran_on), {}
    with tempfile.TemporaryDirectory() as scratch:
        base_folder = None
        if base_files is not None:
            base_folder = Path(scratch) / "base"
            _write_folder(base_folder, base_files)
        here = Path(scratch) / "job"
        record = run_job(job, here, base_folder, processes, threads, ran_on)
        return record, _read_folder(here)


def _read_folder(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _write_folder(folder: Path, files: dict[str, bytes]) -> None:
    """A returned job's files, job.json last (once it says done, the rest is there)."""
    from m3d.formats.atomic import atomic_write

    folder.mkdir(parents=True, exist_ok=True)
    for name in sorted(files, key=lambda n: n == "job.json"):
        atomic_write(folder / name, files[name], overwrite=True)


def _finished(folder: Path) -> dict | None:
    """The record of a job done before, or None."""
    try:
        record = json.loads((folder / "job.json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("status") == "done" else None


def _failed(job: Job, error: str) -> dict:
    return {**job.record(), "status": "failed", "error": error, "seconds": {}, "files": [],
            "total_s": 0.0, "wall_s": 0.0, "ran_on": None}  # fmt: skip

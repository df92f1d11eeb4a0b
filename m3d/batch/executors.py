"""Which jobs of a batch run when, and where: in worker processes on this machine, or as Ray tasks.

Both executors share the bookkeeping of `Batch`: a job whose folder's job.json says done is
skipped (unless forced, which starts its folder afresh); a job starts once the job it edits is
done, and fails at once when that one failed; `stop()` (Ctrl-C, SIGTERM) starts nothing more
and asks the running jobs to save and stop (a second time: to stop at once).

A job runs in a worker (m3d.batch.pipeline.run_job: the stages' own functions), which imports
torch once for all the jobs it runs:

- `run_local`: `jobs` worker processes, each in a session of its own (Ctrl-C at the terminal
  reaches the batch, which asks each worker once), the machine's cores divided among them. A
  worker whose batch ends without asking it (SIGKILL) is told as a Ctrl-C (the parent-death
  signal on Linux, else a watch on its parent): its job saves and stops, and nothing outlives
  the batch.
- `run_ray`: each job a Ray task asking for `cpus` CPUs and `gpus` GPUs, on the cluster at
  `address` or on a local Ray instance. With `shared` the workers write into OUTDIR themselves
  (it must be the same path on every node); otherwise a worker makes the job in a temporary
  folder and returns its files, which the driver writes into OUTDIR.
"""

import contextlib
import json
import multiprocessing
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from functools import partial
from multiprocessing.connection import wait
from pathlib import Path

from m3d.batch.jobs import Job
from m3d.batch.records import finished
from m3d.errors import InputError, M3dError, Terminated
from m3d.formats.atomic import atomic_write

Event = Callable[[str, Job, dict | None], None]  # (what happened, the job, its record)
INTERRUPTIONS = (KeyboardInterrupt, Terminated)


class Batch:
    """The state of a batch run: records by job name, and what may start next."""

    def __init__(self, jobs: list[Job], outdir: Path, force: bool, event: Event) -> None:
        self.outdir, self.event = outdir, event
        self.records: dict[str, dict] = {}
        self.stopping = False
        self.on_stop: Callable[[bool], None] = lambda at_once: None
        self.by_name = {job.name: job for job in jobs}
        self.waiting = []
        for job in jobs:
            folder = self.folder(job)
            if force and folder.exists():
                shutil.rmtree(folder)
            record = finished(folder)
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
        if self.stopping:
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
        self.stopping = True
        self.on_stop(at_once)

    def ended(self, job: Job, outcome: tuple[str, object]) -> None:
        """A job's end in a worker: its record, an interruption, or an error of the worker."""
        what, value = outcome
        if what == "record":
            self.finish(job, value)
        elif what == "interrupted" and self.stopping:
            self.event("interrupted", job, None)
        elif what == "interrupted":  # stopped by a signal from elsewhere
            self.failed(job, "a stage of the job was interrupted")
        else:
            self.failed(job, str(value))

    def failed(self, job: Job, error: str) -> None:
        """Record (in its folder too) a job that ended without a record of its own."""
        record = _failed(job, error)
        _write_folder(self.folder(job), {"job.json": json.dumps(record).encode()})
        self.finish(job, record)


def run_local(batch: Batch, jobs: int) -> None:
    """Run the batch's jobs in `jobs` worker processes on this machine."""
    threads = max(1, (os.cpu_count() or 1) // jobs)
    workers = [Worker(threads) for _ in range(jobs)]
    batch.on_stop = lambda at_once: [w.stop(at_once) for w in workers]
    try:
        while True:
            idle = [w for w in workers if w.job is None]
            for worker, job in zip(idle, batch.ready(len(idle)), strict=False):
                batch.event("started", job, None)
                worker.start(job, batch.folder(job), batch.base(job))
            busy = [w for w in workers if w.job is not None]
            if not busy:
                return
            for worker in Worker.ended(busy, timeout=1.0):
                job, outcome = worker.outcome()
                batch.ended(job, outcome)
                if not worker.process.is_alive():  # it died with its job: a new one instead
                    worker.close()
                    workers[workers.index(worker)] = Worker(threads)
    finally:
        for worker in workers:
            worker.close()


class Worker:
    """A worker process of `run_local`: spawned once (it imports torch once), it runs the jobs
    it is sent one at a time with `threads` torch threads, and says how each ended."""

    def __init__(self, threads: int) -> None:
        context = multiprocessing.get_context("spawn")
        self.connection, theirs = context.Pipe()
        args = (theirs, threads, os.getpid())
        self.process = context.Process(target=_serve, args=args, daemon=True)
        self.process.start()
        theirs.close()
        self.job: Job | None = None
        self.stopped = False

    def start(self, job: Job, folder: Path, base: Path | None) -> None:
        self.job = job
        self.connection.send((job, folder, base))

    @staticmethod
    def ended(workers: list["Worker"], timeout: float) -> list["Worker"]:
        """The workers among `workers` whose job has ended (or whose process has)."""
        ready = wait([w.connection for w in workers], timeout=timeout)
        return [w for w in workers if w.connection in ready]

    def outcome(self) -> tuple[Job, tuple[str, object]]:
        """The job that ended and how: ("record", record), ("interrupted", None) or ("error",
        message)."""
        job, self.job = self.job, None
        try:
            return job, self.connection.recv()
        except (EOFError, OSError):
            self.process.join(timeout=5)
            code = self.process.exitcode
            return job, ("error", f"the worker process of the job ended (exit code {code})")

    def stop(self, at_once: bool) -> None:
        """Ask the running job to save and stop (SIGINT), or to stop at once (a second one)."""
        if self.job is not None and self.process.is_alive():
            os.kill(self.process.pid, signal.SIGTERM if at_once else signal.SIGINT)

    def close(self) -> None:
        if self.process.is_alive():
            with contextlib.suppress(OSError):  # it has ended already
                self.connection.send(None)
            self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
        self.connection.close()


def _serve(connection, threads: int, parent: int) -> None:
    """A worker process: jobs from the batch, one at a time, until told to end (or until the
    batch, process `parent`, is gone)."""
    os.setsid()  # Ctrl-C at the terminal goes to the batch, which asks each worker once
    # The batch's stop requests are SIGINT and SIGTERM, heard even where the batch was started
    # with SIGINT ignored (a background job of a non-interactive shell: `m3d batch ... &`).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminated)
    _stop_with(parent)
    import torch  # once for all the worker's jobs

    from m3d.batch.pipeline import run_job

    torch.set_num_threads(threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    while True:
        try:
            task = connection.recv()
        except (EOFError, OSError, *INTERRUPTIONS):
            return
        if task is None:
            return
        try:
            outcome = ("record", run_job(*task, device))
        except INTERRUPTIONS:
            outcome = ("interrupted", None)
        except Exception as error:  # noqa: BLE001 (one job's trouble; the rest go on)
            outcome = ("error", f"{type(error).__name__}: {error}")
        try:
            connection.send(outcome)
        except OSError:  # the batch is gone
            return


PR_SET_PDEATHSIG = 1  # prctl(2)


def _stop_with(parent: int) -> None:
    """Have this worker interrupted once (SIGINT: its job saves and stops) when process `parent`
    ends, however it ends: through the kernel's parent-death signal on Linux, else by a
    thread that watches for the worker being handed to another parent.

    The kernel sends the parent-death signal each time the worker's parent thread ends, so a
    batch with several threads that is killed sends it several times; a second SIGINT would
    stop the job at once, unsaved. So the signal is SIGUSR1, and its handler interrupts the job
    only once, and only when the worker has been handed to a process other than `parent`."""
    if sys.platform == "linux":
        import ctypes

        signal.signal(signal.SIGUSR1, partial(_parent_ended, parent, []))
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGUSR1, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    else:
        threading.Thread(target=_watch, args=(parent,), daemon=True).start()
    if os.getppid() != parent:  # it ended before the signal was asked for
        os.kill(os.getpid(), signal.SIGINT)


def _parent_ended(parent: int, told: list, signum: int, frame: object) -> None:
    if os.getppid() != parent and not told:
        told.append(True)
        signal.raise_signal(signal.SIGINT)


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGINT)


def _terminated(signum: int, frame: object) -> None:
    raise Terminated()


def run_ray(batch: Batch, address: str | None, cpus: float, gpus: float, shared: bool) -> None:
    """Run the batch's jobs as Ray tasks (see the module's docstring)."""
    import ray  # an optional dependency, used only here

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ray.init(
            address=address, include_dashboard=False, log_to_driver=False, configure_logging=False
        )
    except ConnectionError as error:  # `auto` and no cluster
        raise InputError(f"--ray {address}: {_first_line(error)}") from None
    except Exception as error:  # noqa: BLE001 (Ray's many ways of not starting: one line)
        where = f"the cluster at {address}" if address else "a local Ray"
        raise M3dError(f"--ray: Ray could not start on {where}: {_first_line(error)}") from None
    finally:
        for s, handler in handlers.items():  # ray.init puts its own in place
            signal.signal(s, handler)
    running: dict = {}
    batch.on_stop = lambda at_once: [ray.cancel(ref, force=at_once) for ref in running]
    try:
        task = ray.remote(num_cpus=cpus, num_gpus=gpus)(_ray_job)
        threads = max(1, int(cpus))
        while True:
            for job in batch.ready():
                batch.event("started", job, None)
                base = batch.base(job)
                folder = str(batch.folder(job)) if shared else None
                base_files = None if shared or base is None else _read_folder(base)
                where = str(base) if shared and base else None
                running[task.remote(job, folder, where, base_files, threads)] = job
            if not running:
                return
            done, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in done:
                job = running.pop(ref)
                try:
                    outcome, files = ray.get(ref)
                except ray.exceptions.RayError as error:
                    outcome, files = _ray_failure(error, batch.stopping), {}
                if files:
                    _write_folder(batch.folder(job), files)
                batch.ended(job, outcome)
    finally:
        ray.shutdown()


def _first_line(error: Exception) -> str:
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0] if lines else ''}"[:300]


def _ray_failure(error: Exception, stopping: bool) -> tuple[str, object]:
    """How a Ray task that raised ended: interrupted when the batch is stopping, else failed."""
    if stopping:
        return "interrupted", None
    cause = getattr(error, "cause", None) or error
    return "error", f"the Ray task failed: {_first_line(cause)}"


def _ray_job(job: Job, folder: str | None, base: str | None, base_files, threads: int):
    """A job on a Ray worker: in `folder` (shared storage), or in a temporary folder whose
    files it returns (the base's files given as `base_files`). Its record names the Ray node
    it ran on."""
    import ray
    import torch

    from m3d.batch.pipeline import run_job

    torch.set_num_threads(threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    ran_on = {"ray_node": ray.get_runtime_context().get_node_id()}
    if folder is not None:
        base_folder = Path(base) if base else None
        return ("record", run_job(job, Path(folder), base_folder, device, ran_on)), {}
    with tempfile.TemporaryDirectory() as scratch:
        base_folder = None
        if base_files is not None:
            base_folder = Path(scratch) / "base"
            _write_folder(base_folder, base_files)
        here = Path(scratch) / "job"
        record = run_job(job, here, base_folder, device, ran_on)
        return ("record", record), _read_folder(here)


def _read_folder(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _write_folder(folder: Path, files: dict[str, bytes]) -> None:
    """A returned job's files, job.json last (once it says done, the rest is there)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in sorted(files, key=lambda n: n == "job.json"):
        atomic_write(folder / name, files[name], overwrite=True)


def _failed(job: Job, error: str) -> dict:
    return {
        **job.record(),
        **{"status": "failed", "error": error, "seconds": {}, "files": []},
        **{"total_s": 0.0, "wall_s": 0.0, "ran_on": None, "turntable": None, "viewed": None},
    }

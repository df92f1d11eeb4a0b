"""One job of a batch, stage by stage, in a folder of its own: the `m3d` commands as processes.

    field.m3d      m3d coarse PROMPT (or m3d edit BASE/field.m3d --prompt PROMPT)
    mesh.m3d       m3d refine field.m3d (unless the job skips refine)
    NAME.FORMAT    m3d export, for each format
    NAME.turntable.png  m3d render of the first exported file
    scores         m3d eval, when the prompt is a builtin-world caption (and, for an edit, the
                   voxel IoU with its base's mesh: `iou_against`)
    log.txt        every command's stderr
    job.json       the record: status (done or failed), its one-line error, seconds by stage,
                   scores, files and where it ran (`ran_on`); written last and atomically,
                   so a job is finished only when job.json says done

Optimizing stages save every `SAVE_EVERY` iterations and on Ctrl-C or SIGTERM; `stages.json`
lists the stages that finished. A job run again skips those stages and resumes an unfinished
one from its last save. The commands run with `threads` torch threads each
(OMP_NUM_THREADS), so that concurrent jobs share the machine's cores instead of fighting.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from m3d.batch.jobs import Job
from m3d.formats.atomic import atomic_write

SAVE_EVERY = 50
TURNTABLE = ("--views", "6", "--size", "128")


class JobFailed(Exception):
    """A command of the job failed; the message is its one-line error."""


class Interrupted(Exception):
    """The batch was stopped while the job ran; what it saved stays for a re-run."""


class Processes:
    """The commands running now, so that a stopping batch can ask each to save and stop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: set[subprocess.Popen] = set()
        self.stopping = False

    def run(self, command: list[str], log: Path, env: dict) -> bytes:
        """Run one m3d command (its stderr appended to `log`) and give its stdout."""
        if self.stopping:
            raise Interrupted()
        with open(log, "ab") as err:
            err.write(f"$ m3d {' '.join(command[3:])}\n".encode())
            err.flush()
            with self._lock:  # started and listed at once, so a stop cannot slip between
                process = subprocess.Popen(
                    command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err,
                    env=env, start_new_session=True,  # Ctrl-C reaches the batch, which relays it
                )  # fmt: skip
                self._running.add(process)
                if self.stopping:
                    os.killpg(process.pid, signal.SIGINT)
            try:
                out, _ = process.communicate()
            except BaseException:  # the job itself stopped (a cancelled Ray task): save too
                os.killpg(process.pid, signal.SIGINT)
                process.wait()
                raise
            finally:
                with self._lock:
                    self._running.discard(process)
        if process.returncode in (130, 143) or (self.stopping and process.returncode != 0):
            raise Interrupted()
        if process.returncode != 0:
            raise JobFailed(_last_error(log) or f"m3d {command[3]} exited {process.returncode}")
        return out

    def stop(self, at_once: bool = False) -> None:
        """Ask every running command to save and stop (Ctrl-C), and start no more; `at_once`:
        stop them without saving (SIGTERM: the stage stops within its step)."""
        self.stopping = True
        with self._lock:
            for process in self._running:
                if process.poll() is None:
                    os.killpg(process.pid, signal.SIGTERM if at_once else signal.SIGINT)


def run_job(
    job: Job, folder: Path, base: Path | None, processes: Processes, threads: int,
    ran_on: dict | None = None,
) -> dict:  # fmt: skip
    """Make the job's files in `folder` (`base`: the folder of the job it edits) and return its
    record, also written as folder/job.json; a failure is recorded too, an interruption not.
    The record's `ran_on` says where the job ran: this machine's host name, and whatever
    `ran_on` adds (a Ray worker's node id)."""
    folder.mkdir(parents=True, exist_ok=True)
    began = time.monotonic()
    stages_file = folder / "stages.json"
    finished = json.loads(stages_file.read_text()) if stages_file.is_file() else {}
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    log = folder / "log.txt"
    m3d = [sys.executable, "-m", "m3d"]
    record = {**job.record(), "status": "running", "error": None, "files": [],
              "ran_on": {"host": socket.gethostname(), **(ran_on or {})}}  # fmt: skip

    def stage(name: str, command: list[str], keep: Path | None = None) -> None:
        """Run a stage unless it finished before (`keep`: where its stdout goes)."""
        if name in finished:
            return
        start = time.monotonic()
        out = processes.run(m3d + command, log, env)
        if keep is not None:
            atomic_write(keep, out, overwrite=True)
        finished[name] = round(time.monotonic() - start, 1)
        atomic_write(stages_file, json.dumps(finished).encode(), overwrite=True)

    try:
        field = folder / "field.m3d"
        if job.source is not None:
            if base is None or not (base / "field.m3d").is_file():
                raise JobFailed(f"its base job {job.source!r} has no field")
            stage("edit", _optimizing(
                ["edit", str(base / "field.m3d"), "--prompt", job.prompt], job, job.edit, field,
                prior=job.prior,
            ))  # fmt: skip
        else:
            stage("coarse", _optimizing(["coarse", job.prompt], job, job.coarse, field,
                                        prior=job.prior))  # fmt: skip
        source = field
        if job.refine is not None:
            source = folder / "mesh.m3d"
            stage("refine", _optimizing(["refine", str(field)], job, job.refine, source,
                                        prior=job.refine_prior, seeded=False))  # fmt: skip
        files = []
        for fmt in job.formats:
            target = folder / f"{_stem(job)}.{fmt}"
            stage(f"export.{fmt}", ["export", str(source), "-o", str(target), "--overwrite",
                                    *_options(job.export), *_preset(job)])  # fmt: skip
            files.append(target.name)
        first = folder / files[0]
        turntable = f"{_stem(job)}.turntable.png"  # beside, not over, an OBJ's NAME.png
        stage("render", ["render", str(first), "-o", str(folder / turntable),
                         "--overwrite", *TURNTABLE])  # fmt: skip
        record["scores"] = _scores(job, first, base, stage, folder / "scores.json")
        record.update(status="done", files=files, turntable=turntable)
    except JobFailed as error:
        record.update(status="failed", error=str(error))
    record["seconds"] = dict(finished)
    record["total_s"] = round(sum(v for v in finished.values()), 1)
    record["wall_s"] = round(time.monotonic() - began, 1)
    atomic_write(folder / "job.json", json.dumps(record, indent=1).encode(), overwrite=True)
    return record


def _optimizing(
    command: list[str], job: Job, options: dict, output: Path, prior: str | None,
    seeded: bool = True,
) -> list[str]:  # fmt: skip
    """A coarse, edit or refine command that saves as it goes, resumed from its save if any
    (a resumed run keeps the settings it recorded: the same options, no preset)."""
    resumed = output.is_file()
    if resumed:  # an interrupted run: continue it
        command = [command[0], "--resume", str(output)]
    else:
        if seeded:
            command += ["--seed", str(job.seed)]
        if job.negative_prompt:
            command += ["--negative-prompt", job.negative_prompt]
    if prior:
        command += ["--prior", prior]
    preset = [] if resumed else _preset(job)
    return [*command, *_options(options), *preset, "--save-every", str(SAVE_EVERY),
            "-o", str(output), "--overwrite"]  # fmt: skip


def _preset(job: Job) -> list[str]:
    return ["--preset", job.preset] if job.preset else []


def _options(options: dict) -> list[str]:
    """Command-line options of a stage's table: {'iters': 200, 'keep_geometry': True}."""
    args = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            args.append(flag if value else "--no-" + flag[2:])
        else:
            args += [flag, str(value)]
    return args


def _scores(job: Job, mesh: Path, base: Path | None, stage, keep: Path) -> dict | None:
    """m3d eval's scores of the job's first file, for a builtin-world caption (and, for an
    edit, the IoU with its base's .glb), kept in `keep`."""
    from m3d.errors import InputError
    from m3d.world.captions import parse

    try:
        parse(job.prompt)
    except InputError:
        return None
    command = ["eval", str(mesh), "--prompt", job.prompt, "--samples", "5000"]
    base_files = sorted(base.glob("*.glb")) if base is not None else []
    if job.source is not None and base_files:
        command += ["--against", str(base_files[0])]
    stage("eval", command, keep)
    return json.loads(keep.read_text())


def _stem(job: Job) -> str:
    from m3d.formats.mesh_export import slug

    return slug(job.name)


def _last_error(log: Path) -> str:
    """The last line a command wrote that reads as its error."""
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    return (errors or lines or [""])[-1].strip()

"""The builtin priors' training campaign: runs of tens of hours, in the background, on one core.

    python -m training.campaign start pixel     # start or resume it, detached
    python -m training.campaign status          # one line per run of the plan
    python -m training.campaign stop pixel      # SIGTERM: it saves, then stops
    python -m training.campaign snapshot pixel  # its resume point, into the repository
    python -m training.campaign curves -o c.png # loss and checks against steps, every run

The runs are the tables of training/campaign.toml. A started run is a detached process at the
lowest priority (nice 19, and its session's scheduling group at nice 19 where the kernel has
autogroups: else the new session would take an equal share of its core whatever its nice),
pinned to one core with one thread, so that other work on the machine goes on beside it. It
saves every `save_minutes` and on SIGTERM, and checks its moving average every `accept_every`
steps (training.checks); its log (progress, saves and checks as JSON lines) is what `status`
reads.

Where a run's state lives:

- the exact state (weights, moving average, Adam's moments, step) in STATE/NAME/run.prior,
  outside the repository (STATE: $M3D_CAMPAIGN, else ~/.cache/m3d/campaign), beside its
  log.jsonl and worker.log; a resume from it reaches the weights of an uninterrupted run;
- its resume point in the repository, training/resume/NAME.prior, written by `snapshot` and
  committed: weights and moving average in float16, Adam's moments in bfloat16 (6 to 7 MB). A
  fresh clone on a new machine resumes from it (the state rounded once: close to, not equal to,
  the run it continues), losing at most the steps since the commit;
- its history beside it, training/resume/NAME.log.jsonl (the log thinned, training.curves),
  which a new machine's log starts from and `curves` draws where there is no log.

`start` takes whichever of the two is further along, else begins the run as its table says.
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.common import run as run_command
from m3d.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
PLAN = Path(__file__).with_name("campaign.toml")
KINDS = ("pixel", "vae", "latent")


@dataclass(frozen=True)
class Plan:
    """One run of the campaign, as its table in campaign.toml gives it."""

    kind: str
    steps: int
    init: str | None = None
    camera: bool = False
    reference: bool = False
    mix: str | None = None
    branch_lr_scale: float | None = None
    focal_range: tuple[float, float] | None = None
    widths: tuple[int, int, int] | None = None  # a new pixel prior's U-Net widths
    train: dict | None = None  # recipe settings the run trains on from now (shape_only, ...)
    save_minutes: float = 10.0
    accept_every: int = 2000
    seed: int = 0


def load_plan(path: Path = PLAN) -> dict[str, Plan]:
    """The runs of a campaign file; a key or value it cannot hold is an InputError naming it."""
    try:
        tables = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise InputError(f"{path}: not a readable campaign file ({error})") from None
    known = {f.name for f in fields(Plan)}
    plans = {}
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise InputError(f"{path}: '{name}' is not a table of a run")
        if unknown := sorted(set(table) - known):
            raise InputError(f"{path}: [{name}] has unknown key '{unknown[0]}'")
        if table.get("kind") not in KINDS or not isinstance(table.get("steps"), int):
            raise InputError(f"{path}: [{name}] needs kind ({', '.join(KINDS)}) and steps")
        if not isinstance(table.get("train", {}), dict):
            raise InputError(f"{path}: [{name}] train is a table of recipe settings")
        for key in ("focal_range", "widths"):
            if key in table:
                table = table | {key: tuple(table[key])}
        plans[name] = Plan(**table)
    return plans


def state_root() -> Path:
    return Path(os.environ.get("M3D_CAMPAIGN") or Path.home() / ".cache" / "m3d" / "campaign")


@dataclass(frozen=True)
class RunFiles:
    """Where one run keeps its state."""

    name: str
    folder: Path
    points: Path
    """The folder of the repository's resume points: `resume/` beside the plan file."""

    @classmethod
    def of(cls, name: str, plan: Path = PLAN) -> "RunFiles":
        return cls(name, state_root() / name, plan.parent / "resume")

    @property
    def state(self) -> Path:
        return self.folder / "run.prior"

    @property
    def log(self) -> Path:
        return self.folder / "log.jsonl"

    @property
    def worker_log(self) -> Path:
        return self.folder / "worker.log"

    @property
    def pid(self) -> Path:
        return self.folder / "pid"

    @property
    def point(self) -> Path:
        return self.points / f"{self.name}.prior"

    @property
    def history(self) -> Path:
        """The run's log thinned (training.curves), committed beside its resume point."""
        return self.points / f"{self.name}.log.jsonl"

    def running(self) -> int | None:
        """The pid of this run's live worker, if any."""
        try:
            pid = int(self.pid.read_text())
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            return None
        return pid if b"work" in cmdline and self.name.encode() in cmdline else None

    def record(self, **entry) -> None:
        """Append one JSON line to the run's log."""
        entry = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), **entry}
        with self.log.open("a") as handle:
            handle.write(json.dumps(entry, sort_keys=True) + "\n")

    def entries(self) -> list[dict]:
        if not self.log.is_file():
            return []
        lines = self.log.read_text().splitlines()
        return [json.loads(line) for line in lines if line.strip()]


def _plan_of(name: str) -> Plan:
    path = _plan_path()
    plans = load_plan(path)
    if name not in plans:
        raise InputError(f"no run '{name}' in {path}: choose one of {', '.join(plans)}")
    return plans[name]


def _plan_path() -> Path:
    return click.get_current_context().find_root().params["plan"]


def _files(name: str) -> RunFiles:
    return RunFiles.of(name, _plan_path())


@click.group(context_settings=CONTEXT_SETTINGS)
@click.option(
    "--plan",
    type=click.Path(dir_okay=False, path_type=Path),
    default=PLAN,
    show_default=True,
    help="The campaign file (its resume points live in resume/ beside it).",
)
def main(plan: Path) -> None:
    """The builtin priors' training campaign (training/campaign.toml).

    \b
    Examples:
      python -m training.campaign start pixel
      python -m training.campaign status
      python -m training.campaign stop pixel
      python -m training.campaign snapshot pixel && git add training/resume
      python -m training.campaign curves pixel latent -o curves.png
    """


@main.command()
@click.argument("name")
@verbosity_options
def start(name: str) -> None:
    """Start or resume run NAME in the background (nice 19, one core, one thread)."""
    _plan_of(name)
    files = _files(name)
    if pid := files.running():
        raise InputError(f"{name}: already running (pid {pid}); `stop {name}` first")
    files.folder.mkdir(parents=True, exist_ok=True)
    if not files.log.is_file() and files.history.is_file():  # a new machine: its past so far
        shutil.copyfile(files.history, files.log)
    core = max(os.sched_getaffinity(0))
    env = os.environ | {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}

    def lowest_priority() -> None:  # in the child, after setsid, before it runs anything
        os.nice(19)
        os.sched_setaffinity(0, {core})
        # Its new session is a scheduling group of its own, which nice alone leaves at an
        # equal share of the core: the group yields too (where there are autogroups).
        with contextlib.suppress(OSError):
            Path("/proc/self/autogroup").write_text("19")

    with files.worker_log.open("ab") as log:
        child = subprocess.Popen(
            [sys.executable, "-m", "training.campaign", "--plan", str(_plan_path()), "work", name],
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            start_new_session=True,
            preexec_fn=lowest_priority,
        )
    files.pid.write_text(str(child.pid))
    click.echo(f"{name}: started (pid {child.pid}, core {core}); log {files.log}", err=True)


@main.command()
@click.argument("names", nargs=-1)
@verbosity_options
def status(names) -> None:
    """One line per run (every run of the plan, or NAMES): step, loss, speed, the last check."""
    for name in names or load_plan(_plan_path()):
        _plan_of(name)
        click.echo(status_line(_files(name)))


def status_line(files: RunFiles) -> str:
    entries = files.entries()
    progress = [e for e in entries if "step" in e and "loss" in e]
    checks = [e for e in entries if "checks" in e]
    pid = files.running()
    state = f"running (pid {pid})" if pid else "stopped"
    if not progress:
        return f"{files.name}: {state}, no steps yet"
    last = progress[-1]
    line = (
        f"{files.name}: {state}, step {last['step']}/{last['total']}, loss {last['loss']:.4g}, "
        f"{last['rate']:.2f} it/s"
    )
    if checks:
        scores = ", ".join(f"{k} {v:.4g}" for k, v in sorted(checks[-1]["checks"].items()))
        line += f"; checked at {checks[-1]['step']}: {scores}"
        step = checks[-1]["step"]
        for alarm in (e for e in entries if e.get("event") == "alarm" and e["step"] == step):
            line += f"; ALARM: {alarm['alarm']}"
    return line


@main.command()
@click.argument("name")
@verbosity_options
def stop(name: str) -> None:
    """Stop run NAME: SIGTERM, after which it saves the step it reached."""
    files = _files(name)
    pid = files.running()
    if pid is None:
        raise InputError(f"{name}: not running")
    os.kill(pid, signal.SIGTERM)
    for _ in range(600):  # a step, a save, perhaps a check in progress
        if files.running() is None:
            break
        time.sleep(1)
    click.echo(f"{name}: stopped; {status_line(files)}", err=True)


@main.command()
@click.argument("name")
@verbosity_options
def snapshot(name: str) -> None:
    """Write run NAME's resume point (its last save, compacted) into training/resume/."""
    from m3d.formats.atomic import atomic_write
    from m3d.formats.checkpoint import checkpoint_to_bytes, read_checkpoint_file
    from training.curves import write_history
    from training.resume_point import compact

    files = _files(name)
    if not files.state.is_file():
        raise InputError(f"{name}: no saved state in {files.folder}; start it first")
    data = checkpoint_to_bytes(compact(read_checkpoint_file(files.state, ("prior",))))
    files.points.mkdir(exist_ok=True)
    atomic_write(files.point, data, overwrite=True)
    write_history(files.entries(), files.history)
    click.echo(f"{name}: {files.point} ({len(data) / 2**20:.1f} MiB), {files.history}", err=True)


@main.command()
@click.argument("names", nargs=-1)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The figure (.png).",
)
@verbosity_options
def curves(names, output: Path) -> None:
    """Draw the runs' loss and quick checks against their steps (every run of the plan, or
    NAMES), from each run's log, or from its committed history where this machine has no log."""
    from training.curves import plot, read_entries

    runs = {}
    for name in names or load_plan(_plan_path()):
        _plan_of(name)
        files = _files(name)
        if files.log.is_file():
            runs[name] = files.entries()
        elif files.history.is_file():
            runs[name] = read_entries(files.history)
        else:
            raise InputError(f"{name}: no log in {files.folder} and no {files.history}")
    plot(runs, output)
    click.echo(f"wrote {output}", err=True)


@main.command(hidden=True)
@click.argument("name")
@verbosity_options
def work(name: str) -> None:
    """Run NAME in this process (what `start` runs in the background)."""
    from training.worker import work as run_worker

    run_worker(name, _plan_of(name), _files(name))


if __name__ == "__main__":
    run_command(main, prog_name="python -m training.campaign")

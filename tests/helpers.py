"""How the tests run m3d (in-process, or as a real process), and checks that several test files
share.

`invoke` runs a command line in this process, through the same `m3d.cli.common.run` that the
console script calls, and returns what a user sees: the exit code, stdout and stderr as bytes.
Tests of pipes, signals, terminals and stdin run the real console script through `run([M3D, ...])`.
"""

import logging
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import click
from click.testing import CliRunner

TESTS = Path(__file__).parent
M3D = Path(sys.executable).parent / "m3d"  # the installed console script
TOOL = TESTS / "ckpt_tool.py"


def run(args: list[str], *, input: bytes | None = None, **kwargs) -> subprocess.CompletedProcess:
    """Run a command to completion, capturing bytes; stdin is empty unless `input` is given."""
    env = {**os.environ, "COLUMNS": "100"}
    return subprocess.run(
        args,
        input=input if input is not None else b"",
        capture_output=True,
        timeout=120,
        env=env,
        **kwargs,
    )


@dataclass(frozen=True)
class Result:
    """What one command line left for its user; named as `subprocess.CompletedProcess` does."""

    returncode: int
    stdout: bytes
    stderr: bytes


def invoke(
    args: list[str],
    input: bytes | None = None,
    *,
    cwd: str | os.PathLike | None = None,
    group: click.Command | None = None,
) -> Result:
    """Run `m3d ARGS` (or another `group` built on m3d's CLI machinery) in this process.

    stdin holds `input` (empty by default) and is not a terminal, as neither are stdout and
    stderr; the working folder, the environment, the SIGTERM handler and the m3d logger are
    restored afterwards, so one command leaves nothing behind for the next.
    """
    from m3d.cli.common import run as run_cli

    if group is None:
        from m3d.cli.main import cli as group
    logger = logging.getLogger("m3d")
    saved = (logger.handlers[:], logger.level, logger.propagate)
    sigterm, environ, folder = signal.getsignal(signal.SIGTERM), dict(os.environ), os.getcwd()
    logger.handlers.clear()  # the command logs to the stderr it is given, not a stale one
    code = 0
    try:
        if cwd is not None:
            os.chdir(cwd)
        runner = CliRunner()
        with runner.isolation(input=input or b"", env={"COLUMNS": "100"}) as (out, err, _):
            try:
                run_cli(group, list(args))
            except SystemExit as exit_:
                code = exit_.code  # run() always exits with an int
            sys.stdout.flush()
            sys.stderr.flush()
            stdout, stderr = out.getvalue(), err.getvalue()
    finally:
        os.chdir(folder)
        os.environ.clear()
        os.environ.update(environ)
        signal.signal(signal.SIGTERM, sigterm)
        logger.handlers[:], logger.level, logger.propagate = saved
    return Result(code, stdout, stderr)


def assert_resume_is_exact(make, steps: int = 4):
    """Training `steps` straight equals training half, saving, loading and training the rest;
    and a run interrupted mid-way saves, through the loop, what a resume continues exactly."""
    import pytest

    from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
    from m3d.stages.loop import iterate
    from training.run import from_checkpoint, train

    straight = train(make())
    assert straight.iteration == steps
    first = train(make(), stop=steps // 2)
    data = checkpoint_to_bytes(first.checkpoint())
    resumed = from_checkpoint(checkpoint_from_bytes(data, "x.prior"), "x.prior")
    assert (resumed.recipe.cfg, resumed.iteration) == (first.recipe.cfg, steps // 2)
    _assert_same_weights(straight, train(resumed))

    saved = []

    def save(run):
        saved.append(checkpoint_to_bytes(run.checkpoint()))

    def interrupted(k, generator):
        raise KeyboardInterrupt

    stopped = train(make(), stop=steps // 2 + 1, on_save=save, save_every=steps // 2)
    with pytest.raises(KeyboardInterrupt):  # the loop saves the step the weights have reached
        iterate(stopped, steps, interrupted, on_save=save, save_every=steps // 2)
    assert len(saved) == 2
    again = from_checkpoint(checkpoint_from_bytes(saved[-1], "x.prior"), "x.prior")
    assert again.iteration == steps // 2 + 1
    _assert_same_weights(straight, train(again))


def _assert_same_weights(straight, resumed):
    import torch

    from training.run import named_parameters

    for name, p in named_parameters(straight.recipe).items():
        assert torch.equal(p, named_parameters(resumed.recipe)[name]), name
    if straight.ema is not None:  # the moving average resumes too, and differs from the weights
        weights = named_parameters(straight.recipe)
        assert straight.ema.keys() == resumed.ema.keys() == weights.keys()
        for name, average in straight.ema.items():
            assert torch.equal(average, resumed.ema[name]), name
        assert any(not torch.equal(a, weights[n]) for n, a in straight.ema.items())


def scored(path, prompt: str, **settings) -> dict:
    """What m3d eval reports of the file at `path`, as the library scores it."""
    from m3d.stages import scores
    from m3d.stages.config import EvalConfig

    surface = scores.file_surface(str(path))
    return scores.report(surface, str(path), prompt, None, EvalConfig(**settings))

"""The command-line contract: help, stdin/stdout, TTY refusal, overwrite, atomic writes, errors."""

import json
import os
import pty
import select
import signal
import subprocess
import sys

import click
import pytest
import torch
from builders import tiny_tensors
from helpers import M3D, TOOL

from m3d import __version__
from m3d.cli import io as cli_io
from m3d.cli.common import Terminated, resolve_device, run, verbosity, verbosity_options
from m3d.cli.main import cli
from m3d.errors import InputError
from m3d.formats.atomic import umask
from m3d.formats.checkpoint import checkpoint_from_bytes

COMMANDS = sorted(cli.commands)


def test_help_imports_no_torch():
    code = (
        "import sys\nfrom m3d.cli.main import cli\n"
        f"for args in [['--help'], *[[c, '--help'] for c in {COMMANDS!r}]]:\n"
        "    try:\n        cli.main(args, prog_name='m3d')\n    except SystemExit:\n        pass\n"
        "heavy = [m for m in ('torch', 'safetensors', 'numpy', 'tqdm') if m in sys.modules]\n"
        "print('HEAVY=' + ','.join(heavy), file=sys.stderr)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert "HEAVY=\n" in result.stderr


def test_info_validates_a_checkpoint_without_torch(tmp_path):
    """`m3d info` answers in a fraction of a second: it reads the manifest and checks the
    lineage's configs without importing torch."""
    from builders import tiny_checkpoint

    from m3d.formats.checkpoint import checkpoint_to_bytes

    path = tmp_path / "x.m3d"
    path.write_bytes(checkpoint_to_bytes(tiny_checkpoint()))
    code = (
        "import sys\nfrom m3d.cli.common import run\nfrom m3d.cli.main import cli\n"
        f"try:\n    run(cli, ['info', {str(path)!r}])\nexcept SystemExit as e:\n    code = e.code\n"
        "print('CODE=' + str(code) + ' TORCH=' + str('torch' in sys.modules), file=sys.stderr)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "CODE=0 TORCH=False" in result.stderr, result.stderr


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_help_has_a_shell_example(command, m3d):
    result = m3d(command, "--help")
    assert result.returncode == 0
    text = result.stdout.decode()
    assert "Examples:" in text
    assert any(line.strip().startswith("m3d ") for line in text.split("Examples:")[1].splitlines())


def test_version(m3d):
    result = m3d("--version")
    assert (
        result.returncode == 0 and result.stdout.decode().strip() == f"m3d, version {__version__}"
    )


def test_checkpoint_round_trips_through_a_pipe(tmp_path):
    pipeline = f"set -o pipefail; '{sys.executable}' '{TOOL}' write --seed 4 | '{M3D}' info"
    result = subprocess.run(["bash", "-c", pipeline], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["source"] == "<stdin>"
    assert report["manifest"]["seed"] == 4 and report["manifest"]["kind"] == "field"
    assert report["tensors"]["count"] == len(tiny_tensors("field"))


def test_checkpoint_round_trips_through_a_file_and_stdin(tmp_path, tool, m3d, m3d_process):
    path = tmp_path / "x.field.m3d"
    assert tool("write", "--seed", "2", "-o", str(path)).returncode == 0
    loaded = checkpoint_from_bytes(path.read_bytes(), str(path))
    for name, tensor in tiny_tensors("field", seed=2).items():
        assert torch.equal(loaded.tensors[name], tensor), name
    by_path = json.loads(m3d("info", str(path)).stdout)
    by_stdin = json.loads(m3d_process("info", "-", input=path.read_bytes()).stdout)
    assert by_path["manifest"] == by_stdin["manifest"] and by_path["tensors"] == by_stdin["tensors"]
    assert by_path["bytes"] == path.stat().st_size
    stat = path.stat()
    assert stat.st_mode & 0o777 == 0o666 & ~umask(), "outputs get normal permissions"


def test_info_lists_all_tensors_on_request(tmp_path, tool, m3d):
    path = tmp_path / "x.m3d"
    tool("write", "-o", str(path))
    short = json.loads(m3d("info", str(path)).stdout)["tensors"]
    full = json.loads(m3d("info", "--tensors", str(path)).stdout)["tensors"]
    assert (
        len(short["listed"]) + short["omitted"]
        == full["count"]
        == len(full["listed"])
        > len(short["listed"])
    )
    assert {t["name"]: t["shape"] for t in full["listed"]}["occupancy.density"] == [4, 4, 4]


def _run_on_terminal(args: list[str], stdin_tty: bool = False) -> tuple[int, bytes, bytes]:
    """Run with stdout (and maybe stdin) on a pseudo-terminal; return code, output seen, stderr."""
    leader, follower = pty.openpty()
    stdin = follower if stdin_tty else subprocess.DEVNULL
    process = subprocess.Popen(args, stdin=stdin, stdout=follower, stderr=subprocess.PIPE)
    os.close(follower)
    _, stderr = process.communicate(timeout=120)
    seen = b""
    while select.select([leader], [], [], 0.1)[0]:
        try:
            seen += os.read(leader, 65536)
        except OSError:
            break
    os.close(leader)
    return process.returncode, seen, stderr


def test_refuses_to_write_a_checkpoint_to_a_terminal():
    code, seen, stderr = _run_on_terminal([sys.executable, str(TOOL), "write"])
    assert code == 2 and seen == b""
    assert stderr.decode().strip() == (
        "m3d write: error: refusing to write a binary checkpoint to a terminal: redirect it "
        "(> out.m3d), pipe it (| m3d info) or pass -o PATH"
    )


def test_reading_a_terminal_asks_for_input():
    code, _, stderr = _run_on_terminal([str(M3D), "info"], stdin_tty=True)
    assert (
        code == 2
        and "m3d info: error: no input: give a checkpoint path, or pipe one in" in stderr.decode()
    )


def test_existing_output_is_kept_unless_overwrite(tmp_path, tool):
    path = tmp_path / "x.m3d"
    assert tool("write", "--seed", "1", "-o", str(path)).returncode == 0
    first = path.read_bytes()
    refused = tool("write", "--seed", "2", "-o", str(path))
    assert refused.returncode == 2
    assert (
        refused.stderr.decode().strip()
        == f"m3d write: error: {path}: already exists; pass --overwrite to replace it"
    )
    assert path.read_bytes() == first
    assert tool("write", "--seed", "2", "-o", str(path), "--overwrite").returncode == 0
    assert path.read_bytes() != first
    assert checkpoint_from_bytes(path.read_bytes(), "x").manifest.seed == 2


def test_output_folder_must_exist(tmp_path, tool):
    result = tool("write", "-o", str(tmp_path / "missing" / "x.m3d"))
    assert result.returncode == 2 and "does not exist; create it first" in result.stderr.decode()


@pytest.mark.parametrize(
    ("sig", "code", "word"),
    [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")],
)
def test_interrupted_run_leaves_nothing_behind(tmp_path, sig, code, word):
    path = tmp_path / "x.m3d"
    process = subprocess.Popen(
        [sys.executable, str(TOOL), "write", "--sleep", "60", "-o", str(path)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert process.stderr.readline().strip() == b"working"
    process.send_signal(sig)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == code
    assert stderr.decode().strip() == f"m3d write: {word}; nothing was written"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("failure", [OSError("disk full"), KeyboardInterrupt(), Terminated()])
@pytest.mark.parametrize("overwrite", [False, True])
def test_atomic_write_failure_leaves_old_file_and_no_temporary(
    tmp_path, monkeypatch, failure, overwrite
):
    path = tmp_path / "x.m3d"
    if overwrite:
        path.write_bytes(b"old")

    def fail(fd):
        raise failure

    monkeypatch.setattr(cli_io.os, "fsync", fail)
    with pytest.raises(type(failure)):
        cli_io.atomic_write(path, b"new" * 1000, overwrite=overwrite)
    assert [p.name for p in tmp_path.iterdir()] == (["x.m3d"] if overwrite else [])
    if overwrite:
        assert path.read_bytes() == b"old"


def test_atomic_write_does_not_clobber_a_file_that_appeared(tmp_path):
    path = tmp_path / "x.m3d"
    output = cli_io.Output.prepare(str(path), binary=True)
    path.write_bytes(b"someone else's")
    with pytest.raises(InputError, match="already exists"):
        output.write(b"mine")
    assert path.read_bytes() == b"someone else's" and len(list(tmp_path.iterdir())) == 1


def test_errors_are_one_line_and_tracebacks_need_verbose(tmp_path, m3d):
    missing = tmp_path / "nope.m3d"
    quiet = m3d("info", str(missing))
    assert quiet.returncode == 2
    assert quiet.stderr.decode() == f"m3d info: error: {missing}: no such file\n"
    loud = m3d("info", str(missing), "-v")
    assert loud.returncode == 2 and "Traceback" in loud.stderr.decode()
    assert loud.stderr.decode().splitlines()[-1] == f"m3d info: error: {missing}: no such file"


@pytest.mark.parametrize(
    "args", [["info", "--bogus"], ["nosuch"], ["cameras", "-n", "0"], ["--device", "tpu", "info"]]
)
def test_usage_errors_exit_2_in_one_line(args, m3d):
    result = m3d(*args)
    lines = result.stderr.decode().splitlines()
    assert (
        result.returncode == 2 and len(lines) == 1 and "error:" in lines[0] and "--help" in lines[0]
    )


def test_unexpected_exception_is_reported_as_internal_error(capsys):
    @click.command()
    @verbosity_options
    def boom() -> None:
        raise RuntimeError("kaput")

    with pytest.raises(SystemExit) as exit_info:
        run(boom, [])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err == (
        "m3d: internal error: RuntimeError: kaput "
        "(run with -v for the traceback; please report it)\n"
    )


def test_verbosity_options_work_on_group_and_command():
    seen = []

    @click.group()
    @verbosity_options
    def group() -> None:
        pass

    @group.command()
    @verbosity_options
    def show() -> None:
        seen.append(verbosity())

    for args, expected in [
        (["show"], 0),
        (["-v", "show"], 1),
        (["show", "-vv"], 2),
        (["-v", "show", "-q", "-q"], -1),
    ]:
        with pytest.raises(SystemExit):
            run(group, args)
        assert seen.pop() == expected, args


def test_closed_pipe_is_quiet(m3d):
    pipeline = f"'{M3D}' cameras -n 3000 | head -c 100 > /dev/null; echo ${{PIPESTATUS[0]}}"
    result = subprocess.run(["bash", "-c", pipeline], capture_output=True, text=True, timeout=120)
    assert result.stderr == "" and result.stdout.strip() in ("141", "0")


def test_device_resolution():
    if torch.cuda.is_available():
        assert resolve_device("cuda").type == "cuda" and resolve_device("auto").type == "cuda"
    else:
        assert resolve_device("auto").type == "cpu"
        with pytest.raises(InputError, match="--device cuda: no CUDA device is available"):
            resolve_device("cuda")
    assert resolve_device("cpu").type == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message shown without CUDA")
def test_cuda_request_without_cuda_exits_2(m3d):
    result = m3d("--device", "cuda", "cameras", "-n", "1")
    assert (
        result.returncode == 2
        and "--device cuda: no CUDA device is available" in result.stderr.decode()
    )


def test_cameras_command_writes_json_lines(tmp_path, m3d):
    path = tmp_path / "cams.jsonl"
    result = m3d(
        "cameras",
        "--stage",
        "refine",
        "--preset",
        "paper",
        "-n",
        "5",
        "--seed",
        "3",
        "-o",
        str(path),
    )
    assert result.returncode == 0 and result.stdout == b""
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(records) == 5 and all(1.2 <= r["focal"] <= 1.8 for r in records)
    assert all(r["resolution"] == 512 for r in records)
    again = m3d("cameras", "--stage", "refine", "--preset", "paper", "-n", "5", "--seed", "3")
    assert again.stdout.decode() == path.read_text()
    orbit = [json.loads(line) for line in m3d("cameras", "--orbit", "-n", "4").stdout.splitlines()]
    assert [r["view"] for r in orbit] == ["front", "side", "back", "side"]

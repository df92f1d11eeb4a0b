"""Nothing lost on the way out: every byte sent to stdout is written or the command fails (a full
disk: exit 1 and one line; a reader that went away: exit 141 and nothing said), and `-o` through
a symbolic link or /dev/stdout writes where the link points, never replacing the link itself.
Real processes where the contract is about file descriptors (pipes, redirections)."""

import os
import subprocess

import pytest
from builders import sphere_field_checkpoint
from helpers import M3D, invoke

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes

root_only = pytest.mark.skipif(os.geteuid() != 0, reason="needs root")
EXTRACT = ["extract", "--grid", "12", "--threshold", "2"]


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    path = tmp_path_factory.mktemp("inputs") / "f.m3d"
    path.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    return path


def one_line(stderr: bytes) -> str:
    text = stderr.decode()
    assert "Traceback" not in text and text.count("\n") == 1, text
    return text.strip()


def assert_checkpoint(data: bytes) -> None:
    """`data` is a whole dmtet checkpoint (the reader checks every byte's place)."""
    assert checkpoint_from_bytes(data, "out", kinds=("dmtet",)).kind == "dmtet"


# 1. stdout: every byte or a failure


@pytest.fixture
def small_disk(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    folder = tmp_path / "small"
    folder.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(folder)]
    mounted = subprocess.run(mount, capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def test_a_checkpoint_sent_to_stdout_on_a_full_disk_fails_in_one_line(field, small_disk):
    with open(small_disk / "y.m3d", "wb") as out:  # `m3d extract f.m3d > small/y.m3d`
        result = subprocess.run([M3D, *EXTRACT, str(field)], stdout=out, stderr=subprocess.PIPE)
    assert result.returncode == 1
    assert one_line(result.stderr) == (
        "m3d extract: error: <stdout>: no space left on device; free some space or write elsewhere"
    )


@pytest.mark.parametrize(
    "args", [[*EXTRACT, "{field}"], ["info", "--tensors", "{field}"]], ids=["checkpoint", "json"]
)
def test_dev_full_as_stdout_is_one_line_and_exit_1(field, args):
    command = [M3D, *(a.format(field=field) for a in args)]
    with open("/dev/full", "wb") as full:
        result = subprocess.run(command, stdout=full, stderr=subprocess.PIPE)
    assert result.returncode == 1
    full = "error: <stdout>: no space left on device; free some space or write elsewhere"
    assert one_line(result.stderr).endswith(f": {full}")


def test_a_reader_that_goes_away_gives_141_and_no_message(field):
    """`m3d extract f.m3d | head -c 10`: the checkpoint is larger than a pipe holds, so the
    reader closes while the command is still writing."""
    command = [M3D, *EXTRACT, str(field)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert len(process.stdout.read(10)) == 10
    process.stdout.close()
    stderr = process.stderr.read()
    assert process.wait(60) == 141 and stderr == b"", stderr.decode()


# 2. links are written through; /dev/stdout is stdout; other descriptors are refused


def test_an_output_link_is_written_through_to_its_target(field, tmp_path):
    (tmp_path / "runs").mkdir()
    target = tmp_path / "runs" / "42.m3d"
    target.write_bytes(b"old")
    link = tmp_path / "latest.m3d"
    link.symlink_to(target)
    refused = invoke([*EXTRACT, str(field), "-o", str(link)])
    assert refused.returncode == 2 and target.read_bytes() == b"old"
    assert one_line(refused.stderr).endswith(": already exists; pass --overwrite to replace it")
    result = invoke([*EXTRACT, str(field), "-o", str(link), "--overwrite"])
    assert result.returncode == 0, result.stderr.decode()
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert_checkpoint(target.read_bytes())
    assert sorted(os.listdir(tmp_path)) == ["latest.m3d", "runs"]
    assert os.listdir(tmp_path / "runs") == ["42.m3d"]  # no temporary left in either folder


def test_an_exported_set_through_a_link_lands_beside_its_target(field, tmp_path):
    (tmp_path / "meshes").mkdir()
    target = tmp_path / "meshes" / "cube.obj"
    target.write_bytes(b"old")
    link = tmp_path / "latest.obj"
    link.symlink_to(target)
    args = ["export", str(field), "-o", str(link), "--texture-size", "16", "--resolution", "32"]
    result = invoke([*args, "--overwrite", "-q"])
    assert result.returncode == 0, result.stderr.decode()
    written = sorted(os.listdir(tmp_path / "meshes"))  # the .obj, its .mtl and its texture
    assert len(written) == 3 and {"cube.obj", "cube.mtl"} < set(written), written
    assert all(name.startswith("cube") for name in written), written
    assert b"mtllib cube.mtl" in target.read_bytes()
    assert sorted(os.listdir(tmp_path)) == ["latest.obj", "meshes"] and link.is_symlink()


def test_dev_stdout_as_output_is_stdout_and_stays_a_link(field, tmp_path):
    """`-o /dev/stdout --overwrite > y.m3d`: the checkpoint goes to stdout (here a file) and the
    link is not replaced. /dev/stdout is a link to /proc/self/fd/1 as `stdout` is, made here so
    that no test can replace the machine's own."""
    link = tmp_path / "stdout"
    link.symlink_to("/proc/self/fd/1")
    with open(tmp_path / "y.m3d", "wb") as out:
        command = [M3D, *EXTRACT, str(field), "-o", str(link), "--overwrite"]
        result = subprocess.run(command, stdout=out, stderr=subprocess.PIPE)
    assert result.returncode == 0, result.stderr.decode()
    assert_checkpoint((tmp_path / "y.m3d").read_bytes())
    assert link.is_symlink() and os.readlink(link) == "/proc/self/fd/1"
    assert sorted(os.listdir(tmp_path)) == ["stdout", "y.m3d"]


@pytest.mark.parametrize("name", ["/proc/self/fd/1", "/dev/fd/1"])
def test_a_path_of_fd_1_is_the_stdout_the_command_was_given(field, name):
    result = invoke([*EXTRACT, str(field), "-o", name, "--overwrite"])
    assert result.returncode == 0 and result.stderr == b"", result.stderr.decode()
    assert_checkpoint(result.stdout)


DESCRIPTORS = {"/proc/self/fd/2": "fd 2", "/proc/1/fd/1": "fd 1 of process 1"}


@pytest.mark.parametrize("path", list(DESCRIPTORS))
def test_another_descriptor_as_output_is_refused(field, path):
    result = invoke([*EXTRACT, str(field), "-o", path, "--overwrite"])
    assert result.returncode == 2
    assert one_line(result.stderr) == (
        f"m3d extract: error: {path}: names an open file descriptor ({DESCRIPTORS[path]}), not a "
        "file; m3d writes files, or stdout (leave out -o, or pass -o -)"
    )


def test_export_to_dev_stdout_is_refused(field, tmp_path):
    link = tmp_path / "out.glb"
    link.symlink_to("/proc/self/fd/1")
    result = invoke(["export", str(field), "-o", str(link), "--overwrite"])
    assert result.returncode == 2 and result.stdout == b""
    assert one_line(result.stderr) == (
        f"m3d export: error: {link}: is stdout; export writes files: give a file path"
    )
    assert link.is_symlink()

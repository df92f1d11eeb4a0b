"""What m3d leaves on disk when it writes: special files, modes, previews, sets of files, stale
temporaries, dangling links and full disks. Each case checks the exit code, the one-line message
and what is left."""

import json
import os
import stat
import subprocess
import sys
import threading

import pytest
from builders import sphere_dmtet_checkpoint, sphere_field_checkpoint
from helpers import invoke

from m3d.errors import InputError
from m3d.formats.atomic import atomic_write_set
from m3d.formats.checkpoint import checkpoint_to_bytes

root_only = pytest.mark.skipif(os.geteuid() != 0, reason="needs root")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("inputs")
    (folder / "d.m3d").write_bytes(checkpoint_to_bytes(sphere_dmtet_checkpoint()))
    (folder / "f.m3d").write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    return folder


def one_line(result, code: int) -> str:
    """The single line of stderr of a command that exited with `code`."""
    text = result.stderr.decode()
    assert result.returncode == code, text
    assert "Traceback" not in text and text.count("\n") == 1, text
    return text.strip()


def extract(inputs, *args):
    return invoke(["extract", str(inputs / "f.m3d"), "--grid", "12", "--threshold", "2", *args])


# 1. special files are never replaced; text goes into a pipe or terminal; modes are kept


def test_a_binary_output_into_a_fifo_is_refused(inputs, tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    line = one_line(extract(inputs, "-o", str(fifo), "--overwrite"), 2)
    assert line == (
        f"m3d extract: error: {fifo}: is a named pipe (FIFO), not a file; m3d replaces only "
        f"regular files (to send the data there, write to stdout and redirect: > {fifo})"
    )
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and os.listdir(tmp_path) == ["pipe"]


def test_text_output_is_written_into_a_fifo(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    received = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()), daemon=True)
    reader.start()
    result = invoke(["cameras", "-n", "2", "-o", str(fifo)])
    reader.join(30)
    assert result.returncode == 0 and result.stderr == b"", result.stderr.decode()
    assert [set(json.loads(line)) >= {"view"} for line in received[0].splitlines()] == [True] * 2
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and os.listdir(tmp_path) == ["pipe"]


def test_text_output_is_written_into_a_terminal_and_a_checkpoint_refused(inputs):
    master, slave = os.openpty()
    try:
        terminal = os.ttyname(slave)
        result = invoke(["cameras", "-n", "1", "-o", terminal])
        assert result.returncode == 0 and result.stderr == b"", result.stderr.decode()
        assert b'"view"' in os.read(master, 1 << 16)
        line = one_line(extract(inputs, "-o", terminal, "--overwrite"), 2)
        assert line.startswith(f"m3d extract: error: {terminal}: is a character device, not a")
        assert stat.S_ISCHR(os.stat(terminal).st_mode)
    finally:
        os.close(master)
        os.close(slave)


@root_only
def test_a_character_device_is_never_replaced(inputs, tmp_path):
    device = tmp_path / "null"
    os.mknod(device, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    for result, command in [
        (extract(inputs, "-o", str(device), "--overwrite"), "extract"),
        (invoke(["cameras", "-o", str(device), "--overwrite"]), "cameras"),
    ]:
        line = one_line(result, 2)
        assert line.startswith(f"m3d {command}: error: {device}: is a character device, not a")
    assert os.stat(device).st_rdev == os.makedev(1, 3) and stat.S_ISCHR(os.stat(device).st_mode)
    assert os.listdir(tmp_path) == ["null"]


def test_overwriting_keeps_the_mode_and_owner_of_the_replaced_file(tmp_path):
    path = tmp_path / "cams.jsonl"
    path.write_text("old\n")
    os.chmod(path, 0o600)
    owner = (12345, 12346) if os.geteuid() == 0 else (os.getuid(), os.getgid())
    if os.geteuid() == 0:
        os.chown(path, *owner)
    result = invoke(["cameras", "-n", "1", "-o", str(path), "--overwrite"])
    assert result.returncode == 0 and result.stderr == b"", result.stderr.decode()
    after = os.stat(path)
    assert stat.S_IMODE(after.st_mode) == 0o600 and (after.st_uid, after.st_gid) == owner
    assert b'"view"' in path.read_bytes() and os.listdir(tmp_path) == ["cams.jsonl"]


# 2. the preview image is an output like any other: checked before the run


@pytest.mark.parametrize("command", ["refine", "coarse"])
def test_an_existing_preview_is_refused_before_the_run(inputs, tmp_path, command):
    previews = tmp_path / "previews"
    previews.mkdir()
    image = previews / f"{command}.png"
    image.write_bytes(b"old")
    source = [str(inputs / "d.m3d")] if command == "refine" else ["a red cube"]
    out = tmp_path / "out.m3d"
    result = invoke([command, *source, "--iters", "1", "--preview", str(previews), "-o", str(out)])
    line = one_line(result, 2)
    assert line == f"m3d {command}: error: {image}: already exists; pass --overwrite to replace it"
    assert image.read_bytes() == b"old" and sorted(os.listdir(tmp_path)) == ["previews"]


# 3. sets of files: names as file_names says, all or none


@pytest.mark.parametrize(
    ("name", "written"),
    [
        ("UP.OBJ", ["UP.OBJ", "UP.mtl", "UP_obj_albedo.png"]),
        ("UP.GLB", ["UP.GLB"]),
        ("UP.Ply", ["UP.Ply"]),
    ],
)
def test_upper_case_suffixes_export(inputs, tmp_path, name, written):
    result = invoke(
        ["export", str(inputs / "d.m3d"), "-o", str(tmp_path / name), "--texture-size", "32", "-q"]
    )
    assert result.returncode == 0 and result.stderr == b"", result.stderr.decode()
    assert sorted(os.listdir(tmp_path)) == written
    again = invoke(["export", str(inputs / "d.m3d"), "-o", str(tmp_path / name), "-q"])
    line = one_line(again, 2)
    assert line.endswith(": already exists; pass --overwrite to replace it")


def test_a_set_that_fails_while_writing_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError("write error")

    monkeypatch.setattr(os, "fsync", fsync)
    files = {tmp_path / "s.mtl": b"mtl", tmp_path / "s.png": b"png", tmp_path / "s.obj": b"obj"}
    with pytest.raises(OSError, match="write error"):
        atomic_write_set(files, overwrite=False)
    assert os.listdir(tmp_path) == []


def test_a_set_refused_at_its_last_rename_takes_back_what_it_placed(tmp_path, monkeypatch):
    from m3d.formats import atomic

    link = os.link
    files = {tmp_path / "s.mtl": b"mtl", tmp_path / "s.png": b"png", tmp_path / "s.obj": b"obj"}

    def appear_then_link(source, target):
        if str(target).endswith(".obj"):
            (tmp_path / "s.obj").write_bytes(b"theirs")
        link(source, target)

    monkeypatch.setattr(atomic.os, "link", appear_then_link)
    with pytest.raises(InputError, match="s.obj: already exists"):
        atomic_write_set(files, overwrite=False)
    assert os.listdir(tmp_path) == ["s.obj"] and (tmp_path / "s.obj").read_bytes() == b"theirs"


# 4. temporaries of a killed writer are removed by the next write


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    target = tmp_path / "cams.jsonl"
    script = (
        "import os, sys, time\nfrom pathlib import Path\nfrom m3d.formats import atomic\n"
        "def stall(fd):\n    print('writing', flush=True)\n    time.sleep(60)\n"
        "os.fsync = stall\natomic.atomic_write(Path(sys.argv[1]), b'x' * 1000, overwrite=False)\n"
    )
    writer = subprocess.Popen([sys.executable, "-c", script, str(target)], stdout=subprocess.PIPE)
    assert writer.stdout.readline().strip() == b"writing"
    writer.kill()
    writer.wait(30)
    writer.stdout.close()
    (stale,) = os.listdir(tmp_path)
    assert stale.startswith(f".cams.jsonl.{writer.pid}.") and stale.endswith(".partial")
    alive = tmp_path / f".cams.jsonl.{os.getpid()}.abcdefgh.partial"  # a writer still at work
    foreign = tmp_path / ".cams.jsonl.notes.partial"  # not m3d's naming
    alive.write_bytes(b"")
    foreign.write_bytes(b"")
    result = invoke(["cameras", "-n", "1", "-o", str(target)])
    assert result.returncode == 0 and result.stderr == b"", result.stderr.decode()
    assert sorted(os.listdir(tmp_path)) == sorted([alive.name, foreign.name, "cams.jsonl"])


# 5. a dangling link is refused up front


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_a_dangling_symlink_output_is_refused_up_front(inputs, tmp_path, overwrite):
    link = tmp_path / "out.m3d"
    link.symlink_to(tmp_path / "gone" / "x.m3d")
    line = one_line(invoke(["refine", str(inputs / "d.m3d"), "-o", str(link), *overwrite]), 2)
    assert line == (
        f"m3d refine: error: {link}: is a symbolic link to {tmp_path / 'gone' / 'x.m3d'}, which "
        "does not exist; remove the link or give another path"
    )
    assert os.listdir(tmp_path) == ["out.m3d"] and link.is_symlink() and not link.exists()


# 6. a full disk is one line naming the file


@pytest.fixture
def small_disk(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    folder = tmp_path / "small"
    folder.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def test_a_full_disk_is_one_line_and_leaves_nothing(inputs, small_disk):
    target = small_disk / "x.m3d"
    line = one_line(extract(inputs, "-o", str(target)), 1)
    assert line == (
        f"m3d extract: error: {target}: no space left on device; free some space or write elsewhere"
    )
    assert os.listdir(small_disk) == []


def test_a_full_disk_during_a_set_leaves_none_of_it(inputs, small_disk):
    target = small_disk / "x.obj"
    result = invoke(
        ["export", str(inputs / "d.m3d"), "-o", str(target), "--texture-size", "32", "-q"]
    )
    line = one_line(result, 1)
    assert line == (
        f"m3d export: error: {target}: no space left on device; free some space or write elsewhere"
    )
    assert os.listdir(small_disk) == []

"""Atomic writes: every output m3d writes goes through `atomic_write` (one file) or
`atomic_write_set` (files that belong together, such as an OBJ with its material and texture).

- A file is written to a hidden temporary beside it, `.NAME.PID.XXXXXXXX.partial` (PID: the
  writer's process id), flushed to disk, then renamed into place: readers see the old file or the
  whole new one. On any failure, Ctrl-C or SIGTERM included, the temporaries are removed.
- A set is written whole or not at all: every file goes to its temporary first, and only then
  are they renamed, in the order given (put the main file last: once it exists, all do).
- Without `overwrite` an existing file is never replaced, even one that appeared while the data
  was being written. With it, the new file keeps the replaced one's permission bits and, where
  the writer may set them, its owner and group.
- Only regular files are replaced: a named pipe, socket or device is refused (`InputError`).
- A symbolic link is written through (`write_target`): the file it points to is replaced, its
  temporary beside it in the target's folder, and the link is kept. A path that names an open
  file descriptor (/dev/stdout, /dev/fd/N, /proc/self/fd/N) is no file to replace and is refused.
- Temporaries left by a writer that was killed (`kill -9`, a power cut) are removed by the next
  write to the same target, once their writer's process id no longer runs.
- A full disk is one line naming the path (`M3dError`, exit 1).
"""

import contextlib
import errno
import os
import re
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from m3d.errors import InputError, M3dError

SUFFIX = ".partial"
DESCRIPTOR = re.compile(r"/proc/(self|thread-self|\d+)(?:/task/\d+)?/fd/(\d+)")
_LINK_HOPS = 40  # as the kernel's own limit on links followed
_FULL = {errno.ENOSPC, errno.EDQUOT}
_SPECIAL = {
    stat.S_IFIFO: "named pipe (FIFO)",
    stat.S_IFSOCK: "socket",
    stat.S_IFCHR: "character device",
    stat.S_IFBLK: "block device",
}


def atomic_write(path: Path, data: bytes, *, overwrite: bool) -> None:
    """Write `data` to `path` so that readers see the old file, or the whole new one, never a part.

    The temporary file lives beside `path` (same filesystem, so the rename is atomic) and is removed
    on any failure, Ctrl-C or SIGTERM included.
    """
    atomic_write_set({Path(path): data}, overwrite=overwrite)


def atomic_write_set(files: dict[Path, bytes], *, overwrite: bool) -> None:
    """Write `files` (path: bytes) all or none: every temporary first, then the renames in order.

    On a failure no temporary is left, and without `overwrite` no new file either (those already
    renamed are removed again). With `overwrite`, a failure of a rename itself, after every byte
    is on disk, can leave the earlier files of the set replaced.
    """
    targets = {write_target(path): data for path, data in files.items()}
    for path in targets:
        refuse_special(path)
    temporaries: dict[Path, str] = {}
    placed: list[Path] = []
    current = next(iter(targets), None)
    try:
        for current, data in targets.items():
            remove_stale_temporaries(current)
            temporaries[current] = _write_temporary(current, data, overwrite)
        for current, temporary in list(temporaries.items()):
            _place(temporary, current, overwrite)
            del temporaries[current]
            placed.append(current)
    except BaseException as error:
        for temporary in temporaries.values():
            Path(temporary).unlink(missing_ok=True)
        if not overwrite:
            for path in placed:
                path.unlink(missing_ok=True)
        if isinstance(error, OSError) and error.errno in _FULL:
            raise M3dError(
                f"{current}: no space left on device; free some space or write elsewhere"
            ) from None
        raise


@dataclass(frozen=True)
class Descriptor:
    """An open file descriptor that a path names: its number, and the process it belongs to
    (None: this one)."""

    number: int
    process: int | None = None

    def __str__(self) -> str:
        owner = "" if self.process is None else f" of process {self.process}"
        return f"fd {self.number}{owner}"


def write_target(path: str | Path) -> Path:
    """Where writing `path` puts the file: `path` itself, or through its symbolic links the file
    they point to. A path naming an open file descriptor is an InputError."""
    descriptor = open_descriptor(path)
    if descriptor is not None:
        raise InputError(
            f"{path}: names an open file descriptor ({descriptor}), not a file; m3d writes "
            "files, or stdout (leave out -o, or pass -o -)"
        )
    return Path(os.path.realpath(path)) if os.path.islink(path) else Path(path)


def open_descriptor(path: str | Path) -> Descriptor | None:
    """The descriptor `path` names if, followed through its links, it is one of /proc's
    file-descriptor entries (/dev/stdout, /dev/fd/N and /proc/self/fd/N are); else None."""
    current = Path(os.path.abspath(path))
    for _ in range(_LINK_HOPS):
        current = Path(os.path.realpath(current.parent)) / current.name
        found = DESCRIPTOR.fullmatch(str(current))
        if found:
            pid, number = found.groups()
            mine = pid in ("self", "thread-self") or int(pid) == os.getpid()
            return Descriptor(int(number), None if mine else int(pid))
        if not current.is_symlink():
            return None
        current = current.parent / os.readlink(current)
    return None


def special_kind(path: Path) -> str | None:
    """What `path` is if it is a named pipe, socket or device (links followed), else None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    return _SPECIAL.get(stat.S_IFMT(mode))


def refuse_special(path: Path) -> None:
    """Raise InputError if `path` is something that replacing would destroy (not a plain file)."""
    kind = special_kind(path)
    if kind is not None:
        raise InputError(
            f"{path}: is a {kind}, not a file; m3d replaces only regular files "
            f"(to send the data there, write to stdout and redirect: > {path})"
        )
    if Path(path).is_dir():
        raise InputError(f"{path}: is a directory; give a file name")


def remove_stale_temporaries(path: Path) -> None:
    """Remove the temporaries of `path` (m3d's naming) whose writer's process no longer runs."""
    path = Path(path)
    prefix = f".{path.name}."
    try:
        names = os.listdir(path.parent)
    except OSError:
        return
    for name in names:
        if not (name.startswith(prefix) and name.endswith(SUFFIX)):
            continue
        found = re.fullmatch(r"(\d+)\.[a-z0-9_]{8}", name[len(prefix) : -len(SUFFIX)])
        if found and not _running(int(found.group(1))):
            (path.parent / name).unlink(missing_ok=True)


def _write_temporary(path: Path, data: bytes, overwrite: bool) -> str:
    """A flushed temporary beside `path` holding `data`, with the mode the new file should have."""
    fd, temporary = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=SUFFIX
    )
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        _set_mode(temporary, path if overwrite else None)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return temporary


def _set_mode(temporary: str, replaced: Path | None) -> None:
    """The replaced file's owner, group and mode bits if there is one; else 0666 less umask."""
    try:
        old = os.stat(replaced) if replaced is not None else None
    except OSError:
        old = None
    if old is None:
        os.chmod(temporary, 0o666 & ~umask())
        return
    with contextlib.suppress(OSError):  # not ours to give away: the writer's, with the old mode
        os.chown(temporary, old.st_uid, old.st_gid)
    os.chmod(temporary, stat.S_IMODE(old.st_mode))


def _place(temporary: str, path: Path, overwrite: bool) -> None:
    if overwrite:
        os.replace(temporary, path)
    else:
        _link_new(temporary, path)


def _link_new(temporary: str, path: Path) -> None:
    """Rename without replacing: a file that appeared meanwhile is not clobbered."""
    try:
        os.link(temporary, path)
    except FileExistsError:
        raise InputError(f"{path}: already exists; pass --overwrite to replace it") from None
    except OSError as error:  # no hard links on this filesystem: check, then rename
        if error.errno in _FULL:
            raise
        if os.path.lexists(path):
            raise InputError(f"{path}: already exists; pass --overwrite to replace it") from None
        os.replace(temporary, path)
        return
    os.unlink(temporary)


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # someone else's process, or a pid this platform cannot check
        return True
    return True


def umask() -> int:
    """The process's file-creation mask (read without changing it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask

"""Inputs and outputs of commands: paths or stdin/stdout, atomic writes, refusals made up front.

An `Output` is prepared before any work starts, so a run that could not write its result fails in
its first second, not after an hour; the bytes are written at the end, atomically.
A special file given as -o is never replaced: text goes into a named pipe or terminal, and
anything else is refused. A symbolic link is written through to its target; /dev/stdout (and
/dev/fd/1, /proc/self/fd/1) is stdout.

Every byte sent to stdout is written, flushed and checked (`write_stdout`): a full disk is an
M3dError (exit 1), a reader that went away `ReaderGone` (exit 141, nothing said).
"""

import errno
import os
import re
import select
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from m3d.errors import InputError, M3dError, ReaderGone
from m3d.formats.atomic import (
    Descriptor,
    atomic_write,
    open_descriptor,
    refuse_special,
    write_target,
)

STDIO = (None, "-")
STDOUT = Descriptor(1)  # this process's descriptor 1
TERMINAL_NAMES = re.compile(r"/dev/(tty|pts/|console$)")


def input_argument(f):
    """A positional input path; `-` or nothing reads stdin."""
    return click.argument("input_path", metavar="[INPUT]", required=False, default=None)(f)


def output_options(f):
    """-o/--output PATH (`-` or nothing: stdout) and --overwrite."""
    f = click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")(f)
    return click.option(
        "-o",
        "--output",
        "output_path",
        metavar="PATH",
        default=None,
        help="Where to write the result ('-' or nothing: stdout).",
    )(f)


def file_output_options(what: str, overwrite: str = "Replace OUTPUT if it exists."):
    """-o/--output PATH, a file that must be given (its extension picks the format), and
    --overwrite."""

    def decorate(f):
        f = click.option("--overwrite", is_flag=True, help=overwrite)(f)
        return click.option(
            "-o", "--output", "output_path", metavar="PATH", required=True, help=what
        )(f)

    return decorate


def read_input(path: str | None) -> tuple[bytes, str]:
    """The bytes of the checkpoint at `path`, or on stdin, read no further than its header
    says they go; and the name to use for it in messages."""
    from m3d.formats.checkpoint import read_file
    from m3d.formats.container import read_container

    if path in STDIO:
        if sys.stdin is None or sys.stdin.isatty():
            raise InputError(
                'no input: give a checkpoint path, or pipe one in (m3d coarse "..." | m3d info)'
            )
        return read_container(sys.stdin.buffer, "<stdin>"), "<stdin>"
    return read_file(path), path


def read_checkpoint(path: str | None, kinds: tuple[str, ...] | None = None, needed_by: str = ""):
    """Read and validate a checkpoint from `path` or stdin (see formats.checkpoint)."""
    from m3d.formats.checkpoint import checkpoint_from_bytes, read_checkpoint_file
    from m3d.stages.lineage import check_checkpoint

    if path in STDIO:
        data, source = read_input(path)
        checkpoint = checkpoint_from_bytes(data, source, kinds=kinds, needed_by=needed_by)
    else:
        source = path
        checkpoint = read_checkpoint_file(path, kinds=kinds, needed_by=needed_by)
    return check_checkpoint(checkpoint, source)


@dataclass(frozen=True)
class Output:
    """Where a command's result goes: a file (written atomically) or stdout; or, for text, a named
    pipe or terminal given as `-o`, written into (`stream`) rather than replaced."""

    path: Path | None
    binary: bool
    overwrite: bool
    stream: bool = False

    @classmethod
    def prepare(cls, path: str | None, *, binary: bool, overwrite: bool = False) -> "Output":
        """Check now that the result can be written; raise InputError if not."""
        descriptor = None if path in STDIO else open_descriptor(path)
        if path in STDIO or descriptor == STDOUT:  # /dev/stdout is stdout
            if sys.stdout is None:
                raise InputError("stdout is closed: pass -o PATH, or give the command a stdout")
            if binary and sys.stdout.isatty():
                raise InputError(
                    "refusing to write a binary checkpoint to a terminal: redirect it "
                    "(> out.m3d), pipe it (| m3d info) or pass -o PATH"
                )
            return cls(None, binary, overwrite)
        target = Path(path)
        if descriptor is not None:  # /dev/fd/N: text goes into a pipe or terminal, else refused
            if not binary and _text_stream(target):
                return cls(target, binary, overwrite, stream=True)
            write_target(target)
        try:
            return cls._prepare_file(target, path, binary, overwrite)
        except PermissionError:
            raise InputError(f"{path}: permission denied; give another path") from None

    @classmethod
    def _prepare_file(cls, target: Path, path: str, binary: bool, overwrite: bool) -> "Output":
        if target.is_dir():
            raise InputError(f"{path}: is a directory; give a file name for -o")
        if target.is_symlink() and not target.exists():
            raise InputError(
                f"{path}: is a symbolic link to {os.readlink(target)}, which does not exist; "
                "remove the link or give another path"
            )
        if not binary and _text_stream(target):
            return cls(target, binary, overwrite, stream=True)
        target = write_target(target)  # through a link, to the file it points to
        refuse_special(target)
        if target.exists() and not overwrite:
            raise InputError(f"{path}: already exists; pass --overwrite to replace it")
        parent = target.parent
        if not parent.is_dir():
            raise InputError(f"{path}: folder {parent} does not exist; create it first")
        if not os.access(parent, os.W_OK):
            raise InputError(f"{path}: cannot write in folder {parent} (permission denied)")
        return cls(target, binary, overwrite)

    @property
    def name(self) -> str:
        return "<stdout>" if self.path is None else str(self.path)

    def write(self, data: bytes | str) -> None:
        """Write the whole result; to a file through a temporary file and a rename."""
        payload = data.encode("utf-8") if isinstance(data, str) else data
        if self.path is None:
            write_stdout(payload)
        elif self.stream:
            fd = os.open(self.path, os.O_WRONLY | os.O_NOCTTY)
            try:
                _write_all(lambda view: os.write(fd, view), payload, fd, self.name)
            finally:
                os.close(fd)
        else:
            atomic_write(self.path, payload, overwrite=self.overwrite)


def echo_data(text: str) -> None:
    """A line of text (JSON) on stdout, as `write_stdout` writes."""
    write_stdout((text + "\n").encode("utf-8"))


def write_stdout(payload: bytes) -> None:
    """Write every byte of `payload` to stdout, after what was printed before it; flushed to
    disk when stdout is a file. A full disk or another write error is an M3dError; a closed
    reader is ReaderGone (exit 141, as for a process killed by SIGPIPE)."""
    stream = sys.stdout
    if stream is None:
        raise M3dError("stdout is closed; nothing was written (pass -o PATH)")
    try:
        stream.flush()  # text printed before goes first
    except BrokenPipeError:
        raise ReaderGone() from None
    except OSError as error:
        raise _write_error(error, "<stdout>") from None
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):  # an in-memory stdout (a test, a notebook)
        _write_all(stream.buffer.write, payload, None, "<stdout>")
        stream.buffer.flush()
        return
    _write_all(lambda view: os.write(fd, view), payload, fd, "<stdout>")
    try:
        if stat.S_ISREG(os.fstat(fd).st_mode):
            os.fsync(fd)
    except OSError as error:
        if error.errno not in (errno.EINVAL, errno.EROFS):
            raise _write_error(error, "<stdout>") from None


def _write_all(write, payload: bytes, fd: int | None, name: str) -> None:
    """Call `write` (which may write less than asked) until all of `payload` is written to
    `name`, the stream on file descriptor `fd` (None: an in-memory one)."""
    view, done = memoryview(payload), 0
    while done < len(view):
        try:
            count = write(view[done:])
        except BlockingIOError:  # stdout left non-blocking by another process: wait for room
            count = None
        except BrokenPipeError:
            raise ReaderGone() from None
        except OSError as error:
            raise _write_error(error, name) from None
        if count is None:
            if fd is not None:
                select.select([], [fd], [])
            continue
        done += count


def _write_error(error: OSError, name: str) -> M3dError:
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        return M3dError(f"{name}: no space left on device; free some space or write elsewhere")
    return M3dError(f"{name}: cannot write ({error.strerror or error}); the output is incomplete")


def _text_stream(path: Path) -> bool:
    """Whether `path` is a named pipe or a terminal, which text is written into."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    if stat.S_ISFIFO(mode):
        return True
    # Opening a device can act (a watchdog starts, a tape rewinds): only terminals' names are
    # opened, to ask whether they are terminals.
    if not stat.S_ISCHR(mode) or not TERMINAL_NAMES.match(os.path.realpath(path)):
        return False
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        return os.isatty(fd)
    finally:
        os.close(fd)

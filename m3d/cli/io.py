"""Inputs and outputs of commands: paths or stdin/stdout, atomic writes, refusals made up front.

An `Output` is prepared before any work starts, so a run that could not write its result fails in
its first second, not after an hour; the bytes are written at the end, atomically.
A special file given as -o is never replaced: text goes into a named pipe or terminal, and
anything else is refused.
"""

import os
import re
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from m3d.errors import InputError
from m3d.formats.atomic import atomic_write, refuse_special

STDIO = (None, "-")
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
    """The bytes of `path`, or of stdin; and the name to use for it in messages."""
    from m3d.formats.checkpoint import read_file

    if path in STDIO:
        if sys.stdin is None or sys.stdin.isatty():
            raise InputError(
                'no input: give a checkpoint path, or pipe one in (m3d coarse "..." | m3d info)'
            )
        return sys.stdin.buffer.read(), "<stdin>"
    return read_file(path), path


def read_checkpoint(path: str | None, kinds: tuple[str, ...] | None = None, needed_by: str = ""):
    """Read and validate a checkpoint from `path` or stdin (see formats.checkpoint)."""
    from m3d.formats.checkpoint import checkpoint_from_bytes, read_checkpoint_file
    from m3d.stages.lineage import check_lineage

    if path in STDIO:
        data, source = read_input(path)
        checkpoint = checkpoint_from_bytes(data, source, kinds=kinds, needed_by=needed_by)
    else:
        source = path
        checkpoint = read_checkpoint_file(path, kinds=kinds, needed_by=needed_by)
    check_lineage(checkpoint.manifest, source)
    return checkpoint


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
        if path in STDIO:
            if binary and sys.stdout.isatty():
                raise InputError(
                    "refusing to write a binary checkpoint to a terminal: redirect it "
                    "(> out.m3d), pipe it (| m3d info) or pass -o PATH"
                )
            return cls(None, binary, overwrite)
        target = Path(path)
        if target.is_dir():
            raise InputError(f"{path}: is a directory; give a file name for -o")
        if target.is_symlink() and not target.exists():
            raise InputError(
                f"{path}: is a symbolic link to {os.readlink(target)}, which does not exist; "
                "remove the link or give another path"
            )
        if not binary and _text_stream(target):
            return cls(target, binary, overwrite, stream=True)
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
            sys.stdout.buffer.write(payload)
            sys.stdout.buffer.flush()
        elif self.stream:
            with open(self.path, "wb") as stream:
                stream.write(payload)
        else:
            atomic_write(self.path, payload, overwrite=self.overwrite)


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

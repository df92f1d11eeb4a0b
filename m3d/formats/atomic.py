"""Atomic writes of single files: every output m3d writes goes through `atomic_write`.

Without `overwrite` an existing file is never replaced, even one that appeared while the data
was being written.
"""

import os
import tempfile
from pathlib import Path

from m3d.errors import InputError


def atomic_write(path: Path, data: bytes, *, overwrite: bool) -> None:
    """Write `data` to `path` so that readers see the old file, or the whole new one, never a part.

    The temporary file lives beside `path` (same filesystem, so the rename is atomic) and is removed
    on any failure, Ctrl-C or SIGTERM included.
    """
    path = Path(path)
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, 0o666 & ~_umask())
        if overwrite:
            os.replace(temporary, path)
        else:
            _link_new(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _link_new(temporary: str, path: Path) -> None:
    """Rename without replacing: a file that appeared meanwhile is not clobbered."""
    try:
        os.link(temporary, path)
    except FileExistsError:
        raise InputError(f"{path}: already exists; pass --overwrite to replace it") from None
    except OSError:  # no hard links on this filesystem: check, then rename
        if path.exists():
            raise InputError(f"{path}: already exists; pass --overwrite to replace it") from None
        os.replace(temporary, path)
        return
    os.unlink(temporary)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask

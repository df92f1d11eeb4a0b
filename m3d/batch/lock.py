"""One batch at a time in a batch folder: OUTDIR/.m3d-batch.lock, held with flock(2) for as
long as the batch runs.

A second batch on the same folder is refused at once (exit code 2), saying which process holds
it. The kernel lets go of the lock when the holder ends, however it ends (SIGKILL and a crash
included), so a lock is never left stale; the file stays, naming the last holder, and is not
a job's folder.
"""

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from m3d.errors import InputError

LOCK_NAME = ".m3d-batch.lock"


@contextlib.contextmanager
def holding(outdir: Path) -> Iterator[None]:
    """Hold OUTDIR's lock for the body of the `with`; an InputError if another process has it."""
    path = outdir / LOCK_NAME
    try:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as error:
        raise InputError(f"{path}: cannot be written ({error.strerror}); give another -o") from None
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(
                f"{outdir}: another m3d batch is running in this folder ({_holder(path)}); "
                "wait for it to end, or give another -o"
            ) from None
        except OSError as error:  # a file system without locks
            raise InputError(
                f"{path}: cannot be locked ({error.strerror}); give -o a folder on a file "
                "system with locks"
            ) from None
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        os.ftruncate(descriptor, 0)
        os.pwrite(descriptor, json.dumps(holder).encode(), 0)
        yield
    finally:
        os.close(descriptor)  # lets go of the lock


def _holder(path: Path) -> str:
    """Who holds the lock in `path`, as it wrote there."""
    try:
        holder = json.loads(path.read_bytes()[:1000])
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(holder["since"])))
        return f"process {int(holder['pid'])} on {str(holder['host'])[:64]}, since {since}"
    except (OSError, ValueError, KeyError, TypeError, OverflowError):
        return "a process that has not said which yet"

"""The compiled CPU kernel of the hash encoding (hashgrid.c), built at first use.

The C source is compiled with the system's C compiler (`cc`, `gcc` or `clang`; `-O3 -fopenmp`,
and `-march=native` where the compiler takes it, so the corner loops use the machine's widest
SIMD) into m3d's cache folder (`kernels/` under m3d.cache's folder), keyed by the source's hash
and the processor's model and feature flags, so a shared home folder never hands one machine a
library built for another's instructions. The library is
called through ctypes, so installing m3d needs no compiler and no torch headers. Without a
compiler, or with ``M3D_KERNELS=0``, `library()` returns None and m3d uses the pure PyTorch
version (same results, slower).
"""

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from functools import cache
from pathlib import Path

from m3d.cache import cache_folder

log = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("hashgrid.c")


@cache
def library() -> ctypes.CDLL | None:
    """The loaded kernel, or None when it cannot be built here (then the fallback runs)."""
    if os.environ.get("M3D_KERNELS", "1") == "0":
        return None
    try:
        return _load(_build())
    except (OSError, subprocess.SubprocessError, RuntimeError) as error:
        log.info("hash-grid kernel unavailable (%s); using the PyTorch version", error)
        return None


def _build() -> Path:
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + _processor().encode()).hexdigest()[:16]
    target = cache_folder("kernels") / f"hashgrid-{key}.so"
    if target.is_file():
        return target
    compiler = next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
    if compiler is None:
        raise RuntimeError("no C compiler found")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as folder:
        built = Path(folder) / target.name
        command = [compiler, "-O3", "-fPIC", "-shared", "-fopenmp", str(SOURCE), "-o", str(built)]
        result = subprocess.run(
            command[:2] + ["-march=native"] + command[2:], capture_output=True, timeout=120
        )
        if result.returncode != 0:  # a compiler or processor without -march=native
            result = subprocess.run(command, capture_output=True, timeout=120)
        if result.returncode != 0:
            raise RuntimeError(result.stderr.decode(errors="replace").strip()[:200])
        os.replace(built, target)  # atomic: concurrent builds leave one complete file
    return target


def _processor() -> str:
    """The machine's architecture, and on Linux its processor model and instruction flags."""
    described = platform.machine()
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return described + platform.processor()
    wanted = ("model name", "flags", "Features")
    return described + "".join(dict.fromkeys(line for line in info if line.startswith(wanted)))


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    pointer, size = ctypes.c_void_p, ctypes.c_int64
    lib.hashgrid_forward.argtypes = [pointer] * 4 + [size] * 4
    lib.hashgrid_backward.argtypes = [pointer] * 4 + [size] * 4
    lib.hashgrid_forward.restype = lib.hashgrid_backward.restype = None
    return lib

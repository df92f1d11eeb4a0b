"""Helpers for benchmarks: medians of repeated timings, printed as JSON lines."""

import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

M3D = str(Path(sys.executable).parent / "m3d")  # the command of this environment
COLOR_WORDS_APART = 8.1
"""Half the CIEDE2000 distance of the closest two colour words (blue and purple): a colour error
below it names the right colour."""


COLLAPSED = "collapsed after its restarts (m3d coarse exit 1, no field)"
"""What a benchmark records of a coarse run that ends collapsed: a failed run, not a field."""


def made_field(command: list[str], **kwargs) -> bool:
    """Run an `m3d coarse` command: True when it wrote its field, False when it ended collapsed
    (exit code 1); any other failure raises."""
    made = subprocess.run(command, **kwargs)
    if made.returncode == 1:
        return False
    made.check_returncode()
    return True


def median_seconds(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def emit(**record: object) -> None:
    print(json.dumps(record, sort_keys=True), flush=True)
    sys.stdout.flush()


def m3d_eval(path: Path, prompt: str | None = None, against: Path | None = None) -> dict:
    """`m3d eval` of `path` against a caption, another mesh (`--against`) or both, as a dict."""
    args = [M3D, "eval", str(path)]
    args += ["--prompt", prompt] if prompt else []
    args += ["--against", str(against)] if against else []
    return json.loads(subprocess.run(args, check=True, capture_output=True).stdout)

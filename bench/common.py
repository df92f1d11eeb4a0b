"""Helpers for benchmarks: medians of repeated timings, printed as JSON lines."""

import json
import statistics
import sys
import time
from collections.abc import Callable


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

"""The loop of every resumable run (the stages' optimisations and the priors' training).

A run is anything with `iteration`, `seconds` and `seed`. Iteration k calls `step(k, generator)`
with a generator seeded by (seed, k), so a resumed run draws exactly what an uninterrupted one
would; progress is reported after each iteration, `on_save(run)` is called every `save_every`
iterations and, when the run saves as it goes, once more on Ctrl-C or SIGTERM before the
interruption is let through.
"""

import time
from collections.abc import Callable, Mapping
from typing import Protocol, runtime_checkable

from m3d.errors import Terminated
from m3d.stages.progress import Progress, ProgressEvent

INTERRUPTIONS = (KeyboardInterrupt, Terminated)


@runtime_checkable
class Resumable(Protocol):
    iteration: int
    seconds: float
    seed: int


def generator_for(seed: int, k: int):
    """The generator of iteration k of a run seeded `seed`."""
    import torch

    return torch.Generator().manual_seed(seed * 1_000_003 + k)


def iterate(
    run: Resumable,
    total: int,
    step: Callable[[int, object], Mapping[str, float]],
    progress: Progress | None = None,
    *,
    stop: int | None = None,
    on_save: Callable[[Resumable], None] | None = None,
    save_every: int = 0,
):
    """Run `step` until `stop` (default `total`); `step` returns the named scalars that
    progress reports for its iteration."""
    began = time.monotonic() - run.seconds
    stop = total if stop is None else stop
    try:
        while run.iteration < stop:
            k = run.iteration
            metrics = step(k, generator_for(run.seed, k))
            run.iteration, run.seconds = k + 1, time.monotonic() - began
            if progress is not None:
                progress(ProgressEvent(k + 1, total, metrics))
            if on_save is not None and save_every and run.iteration % save_every == 0:
                on_save(run)
    except INTERRUPTIONS:
        if on_save is not None and save_every:
            on_save(run)  # the work so far; --resume continues it
        raise
    return run

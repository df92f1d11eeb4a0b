"""The loop of every resumable run (the stages' optimisations and the priors' training).

A run is anything with `iteration`, `seconds` and `seed`. Iteration k calls `step(k, generator)`
with a generator seeded by (seed, k), so a resumed run draws exactly what an uninterrupted one
would; progress is reported after each iteration, `on_save(run)` is called every `save_every`
iterations (or, with `save_seconds`, once that long has passed since the last save) and, when
the run saves as it goes, once more on Ctrl-C or SIGTERM before the interruption is let through.

An interruption is honoured only between iterations: Ctrl-C or SIGTERM during a step sets a
flag, the step finishes, and the loop stops at the boundary, so a saved run is always one
consistent iteration (never one parameter group a step ahead of another). A second Ctrl-C or
SIGTERM during the same step stops at once, and then nothing is saved.
"""

import signal
import threading
import time
from collections.abc import Callable, Mapping
from typing import Protocol, runtime_checkable

import torch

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
    return torch.Generator().manual_seed((seed * 1_000_003 + k) % 2**64)


def iterate(
    run: Resumable,
    total: int,
    step: Callable[[int, object], Mapping[str, float]],
    progress: Progress | None = None,
    *,
    stop: int | None = None,
    on_save: Callable[[Resumable], None] | None = None,
    save_every: int = 0,
    save_seconds: float = 0.0,
):
    """Run `step` until `stop` (default `total`); `step` returns the named scalars that
    progress reports for its iteration."""
    began = time.monotonic() - run.seconds
    stop = total if stop is None else stop
    held, saved_at, last_save = HeldInterruptions(), None, time.monotonic()
    saves = on_save is not None and bool(save_every or save_seconds)
    try:
        with held:
            while run.iteration < stop:
                k = run.iteration
                metrics = step(k, generator_for(run.seed, k))
                run.iteration, run.seconds = k + 1, time.monotonic() - began
                if progress is not None:
                    progress(ProgressEvent(k + 1, total, metrics))
                due = save_every and run.iteration % save_every == 0
                if saves and (due or time.monotonic() - last_save >= save_seconds > 0):
                    on_save(run)
                    saved_at, last_save = run.iteration, time.monotonic()
                held.let_through()
    except INTERRUPTIONS:
        if saves and not held.torn and saved_at != run.iteration:
            on_save(run)  # the work so far, whole iterations only; --resume continues it
        raise
    return run


class HeldInterruptions:
    """Ctrl-C and SIGTERM held until `let_through` (in the main thread; elsewhere signals are
    not delivered to this code anyway). A second one while held is raised at once: `torn`."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.pending: int | None = None
        self.torn = False
        self.previous: dict = {}

    def __enter__(self) -> "HeldInterruptions":
        if threading.current_thread() is threading.main_thread():
            self.previous = {s: signal.getsignal(s) for s in self.SIGNALS}
            self.previous = {s: h for s, h in self.previous.items() if h is not signal.SIG_IGN}
            for s in self.previous:
                signal.signal(s, self._hold)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler)

    def let_through(self) -> None:
        """Raise the interruption that arrived during the iteration just finished, if any."""
        if self.pending is not None:
            raise _interruption(self.pending)

    def _hold(self, signum: int, frame: object) -> None:
        if self.pending is not None:  # asked twice: stop now, mid-step
            self.torn = True
            raise _interruption(signum)
        self.pending = signum


def _interruption(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated()

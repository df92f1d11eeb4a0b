"""What a stage tells the outside world while it runs: one `ProgressEvent` per iteration."""

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ProgressEvent:
    """Iteration `step` (1-based) of `total`, with the loss and any other scalar metrics."""

    step: int
    total: int
    loss: float | None = None
    metrics: Mapping[str, float] = field(default_factory=dict)


Progress = Callable[[ProgressEvent], None]


def iterate(
    run,
    total: int,
    step: Callable[[int, object], tuple[float, dict]],
    progress: Progress,
    stop: int | None = None,
    on_save: Callable[[object], None] | None = None,
    save_every: int = 0,
):
    """The optimization loop of a resumable stage run (anything with `iteration`, `seconds`
    and `seed`): iteration k calls `step(k, generator)` with a generator seeded by (seed, k),
    so a resumed run draws exactly what an uninterrupted one would; reports progress, and
    calls `on_save(run)` every `save_every` iterations. Runs until `stop` (default `total`)."""
    import time

    import torch

    began = time.monotonic() - run.seconds
    stop = total if stop is None else stop
    while run.iteration < stop:
        k = run.iteration
        loss, metrics = step(k, torch.Generator().manual_seed(run.seed * 1_000_003 + k))
        run.iteration, run.seconds = k + 1, time.monotonic() - began
        progress(ProgressEvent(k + 1, total, loss, metrics))
        if on_save is not None and save_every and run.iteration % save_every == 0:
            on_save(run)
    return run

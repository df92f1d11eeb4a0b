"""What a stage tells the outside world while it runs: one `ProgressEvent` per iteration; and
the reporter that shows them (commands, and a batch over its jobs and in its jobs' logs).

On a terminal: a bar with the step, the stage's named scalars, the rate and ETA (tqdm).
Elsewhere (CI logs, files, pipes): one plain line at the first step, then every `interval`
seconds, and at the last.
"""

import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from io import TextIOBase


@dataclass(frozen=True)
class ProgressEvent:
    """Iteration `step` (1-based) of `total`, with the named scalars of that iteration."""

    step: int
    total: int
    metrics: Mapping[str, float] = field(default_factory=dict)


Progress = Callable[[ProgressEvent], None]


class ProgressReporter:
    """A `Progress` callback; use as a context manager so the bar is closed."""

    def __init__(
        self,
        label: str,
        *,
        stream: TextIOBase | None = None,
        enabled: bool = True,
        interval: float = 10.0,
        clock=time.monotonic,
        unit: str = "iteration",
    ) -> None:
        self.label, self.stream, self.enabled = label, stream or sys.stderr, enabled
        self.unit = unit
        self.interval, self.clock = interval, clock
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None
        self._created = clock()
        self._start: tuple[float, int] | None = None  # (time, steps done before this run)
        self._last_line = -float("inf")

    def __enter__(self) -> "ProgressReporter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __call__(self, event: ProgressEvent) -> None:
        if not self.enabled:
            return
        now = self.clock()
        if self._start is None:
            self._start = (self._created, event.step - 1)
        if self.tty:
            self._update_bar(event)
        elif now - self._last_line >= self.interval or event.step >= event.total:
            self._last_line = now
            self.stream.write(self.line(event, now) + "\n")
            self.stream.flush()

    def line(self, event: ProgressEvent, now: float) -> str:
        """'coarse: iteration 120/5000 (2%), sds_grad2 0.1234, 3.20 it/s, ETA 0:25:24'."""
        rate = self._rate(event, now)
        percent = 100 * event.step // max(event.total, 1)
        parts = [f"{self.label}: {self.unit} {event.step}/{event.total} ({percent}%)"]
        parts += [f"{name} {value:.4g}" for name, value in event.metrics.items()]
        if rate is not None:
            eta = (event.total - event.step) / rate if rate > 0 else float("inf")
            per = "it" if self.unit == "iteration" else self.unit
            parts += [f"{rate:.2f} {per}/s", f"ETA {_clock(eta)}"]
        return ", ".join(parts)

    def note(self, text: str) -> None:
        """A line of its own (above the bar on a terminal), unless disabled."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _rate(self, event: ProgressEvent, now: float) -> float | None:
        start_time, start_step = self._start
        steps, seconds = event.step - start_step, now - start_time
        return steps / seconds if seconds > 0 and steps > 0 else None

    def _update_bar(self, event: ProgressEvent) -> None:
        from tqdm import tqdm

        if self._bar is None:
            self._bar = tqdm(
                total=event.total,
                initial=event.step - 1,
                desc=self.label,
                file=self.stream,
                unit="it" if self.unit == "iteration" else self.unit,
                dynamic_ncols=True,
                leave=True,
            )
        postfix = {k: f"{v:.4g}" for k, v in event.metrics.items()}
        self._bar.set_postfix(postfix, refresh=False)
        self._bar.update(event.step - self._bar.n)


def _clock(seconds: float) -> str:
    if seconds == float("inf"):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"

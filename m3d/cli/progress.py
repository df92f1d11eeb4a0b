"""The progress callback that commands hand to stages.

On a terminal: a bar with iteration, the stage's named scalars, it/s and ETA (tqdm). Elsewhere
(CI logs, files, pipes): one plain line at the first iteration, then every `interval` seconds,
and at the last.
"""

import sys
import time
from io import TextIOBase

from m3d.stages.progress import ProgressEvent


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
    ) -> None:
        self.label, self.stream, self.enabled = label, stream or sys.stderr, enabled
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
        parts = [f"{self.label}: iteration {event.step}/{event.total} ({percent}%)"]
        parts += [f"{name} {value:.4g}" for name, value in event.metrics.items()]
        if rate is not None:
            eta = (event.total - event.step) / rate if rate > 0 else float("inf")
            parts += [f"{rate:.2f} it/s", f"ETA {_clock(eta)}"]
        return ", ".join(parts)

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
                unit="it",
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


def command_progress(label: str) -> ProgressReporter:
    """The reporter for the running command: silent under -q."""
    from m3d.cli.common import verbosity

    return ProgressReporter(label, enabled=verbosity() >= 0)


class Phases:
    """One progress reporter per phase of a run (personalize: class images, then each prior),
    each closed when the next begins; labelled `label` and the phase's name."""

    def __init__(self, label: str) -> None:
        self.label, self.current = label, None

    def reporter(self, phase: str) -> ProgressReporter:
        self.close()
        self.current = command_progress(f"{self.label} {phase}")
        return self.current

    def close(self) -> None:
        if self.current is not None:
            self.current.close()

    def __enter__(self) -> "Phases":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

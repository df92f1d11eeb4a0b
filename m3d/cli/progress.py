"""The progress of the running command: the shared reporter (m3d.stages.progress), silent
under -q; one reporter per phase of a run that has several (personalize)."""

from m3d.cli.common import verbosity
from m3d.stages.progress import ProgressReporter


def command_progress(label: str, unit: str = "iteration") -> ProgressReporter:
    """The reporter for the running command: silent under -q."""
    return ProgressReporter(label, enabled=verbosity() >= 0, unit=unit)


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

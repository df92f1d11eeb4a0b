"""What a stage tells the outside world while it runs: one `ProgressEvent` per iteration."""

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ProgressEvent:
    """Iteration `step` (1-based) of `total`, with the named scalars of that iteration."""

    step: int
    total: int
    metrics: Mapping[str, float] = field(default_factory=dict)


Progress = Callable[[ProgressEvent], None]

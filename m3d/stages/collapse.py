"""Fields that collapse: emptied, or filling their bound.

The coarse and edit stages measure their field's occupied volume (the density above the
automatic surface level, on a 48³ grid over the bounding sphere) at the `collapse_checks`
fractions of a run and at its end, against `collapse_volume` (the coarse config's; an edit uses
its input's coarse record). A collapsed coarse field starts again with a derived seed while
`restarts` last (m3d.stages.coarse); a run that ends collapsed is a failure (`CollapsedError`,
exit 1, one line naming the collapse and what to try) and is not written, unless its config
says `keep_collapsed`: then the field is kept with a `collapsed` record after its own, and
every later stage refuses it (`refuse_collapsed`) while `m3d eval`, `m3d render` and
`m3d info` still read it.
"""

from dataclasses import dataclass

import torch

from m3d.errors import CollapsedError, InputError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import StageRecord
from m3d.geometry.isosurface import auto_threshold

RECORD = "collapsed"
"""The lineage record of a field kept though its run ended collapsed (`keep_collapsed`)."""
HINTS = {
    "coarse": "try another --seed or more --restarts",
    "edit": "try another --seed, or a larger --structure-weight",
}


@dataclass(frozen=True)
class Collapse:
    """What happened to a field: 'emptied' or 'fills its bound', at `volume` (world units
    cubed), outside `bounds`."""

    what: str
    volume: float
    bounds: tuple[float, float]

    def describe(self) -> str:
        low, high = self.bounds
        limit = f"below {low:g}" if self.what == "emptied" else f"above {high:g}"
        return f"{self.what} (occupied volume {self.volume:.3g}, {limit})"


def check_points(fractions, iters: int, done: int) -> list[int]:
    """The iterations after `done` at which a run of `iters` checks its volume: the
    `collapse_checks` `fractions` of the run and its end (the end alone when none is left)."""
    checks = sorted({round(f * iters) for f in fractions} | {iters})
    return [c for c in checks if c > done] or [iters]


def collapse(geometry, volume_cfg) -> Collapse | None:
    """The collapse of a field whose occupied volume lies outside the coarse config
    `volume_cfg`'s `collapse_volume`; None when it does not."""
    low, high = volume_cfg.collapse_volume
    volume = occupied_volume(geometry, volume_cfg)
    if volume < low:
        return Collapse("emptied", volume, (low, high))
    if volume > high:
        return Collapse("fills its bound", volume, (low, high))
    return None


def occupied_volume(geometry, cfg, resolution: int = 48) -> float:
    """Volume (world units cubed) of the bounding sphere where the density is above the
    automatic surface level, on a `resolution`-cubed grid (`cfg`: a coarse config)."""
    device = next(geometry.parameters()).device
    r = cfg.bound_radius
    axis = torch.linspace(-r, r, resolution, device=device)
    points = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        dense = geometry.density(points) > auto_threshold(cfg.samples_per_ray)
    inside = points.norm(dim=-1) < r
    return float((dense & inside).sum()) * (2 * r / (resolution - 1)) ** 3


def ended_collapsed(run, found: Collapse, attempts: str = ""):
    """A run that ends with its field collapsed: kept with its verdict when its config says
    `keep_collapsed`, else the stage's failure (`attempts`: what was tried, for the message)."""
    if run.cfg.keep_collapsed:
        run.collapsed = {"stage": run.stage, "collapse": found.what, "volume": found.volume}
        return run
    raise CollapsedError(
        f"the field {found.describe()} at iteration {run.iteration}{attempts}; "
        f"{HINTS[run.stage]} (--keep-collapsed writes it anyway)"
    )


def collapsed_record(run) -> tuple[StageRecord, ...]:
    """The `collapsed` record that follows a kept collapsed run's own (none for a healthy one)."""
    if run.collapsed is None:
        return ()
    return (StageRecord(RECORD, dict(run.collapsed), run.iteration, run.seconds),)


def refuse_collapsed(checkpoint: Checkpoint, source: str, needed_by: str) -> Checkpoint:
    """`checkpoint` itself, unless its lineage records a field kept collapsed: that is an
    input error of one line, for every stage that would build on it."""
    record = next((r for r in checkpoint.manifest.lineage if r.stage == RECORD), None)
    if record is None:
        return checkpoint
    stage, what = record.config.get("stage", "coarse"), record.config.get("collapse", "collapsed")
    raise InputError(
        f"{source}: its field collapsed in {stage} ({what}) and was kept with --keep-collapsed; "
        f"{needed_by} refuses it: make the field again ({HINTS.get(stage, HINTS['coarse'])})"
    )

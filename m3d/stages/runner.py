"""The run of every SDS stage (coarse, edit, refine): start or resume, optimize, save.

A stage supplies its representation and its optimization as a `Stage`: `start` builds a new
run's modules and optimizer from the request (a fresh field, the input's field, the extracted
mesh), `restore` a resumed run's from its checkpoint, and `optimize` renders and scores in the
loop they share (m3d.stages.sds_loop); the stage resolved the request's config before
(m3d.stages.request: the preset's with the options given, or the resumed run's own). The
runner restores a resumed run's optimizer state, encodes the request's reference images once
for the run's priors (m3d.stages.guidance), saves the run as it goes (`Saving`: every `every`
iterations and on Ctrl-C or SIGTERM) and gives the final checkpoint, with the optimizer's state
when the run saved as it went.
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import unpack_optimizer
from m3d.stages.progress import Progress
from m3d.stages.request import Request, recorded_config
from m3d.stages.sds_loop import SDSRun

OnSave = Callable[[SDSRun], None]


@dataclass(frozen=True)
class Saving:
    """Where a run's resumable checkpoints go while it runs: `write(checkpoint)` every `every`
    iterations, and once more on Ctrl-C or SIGTERM."""

    write: Callable[[Checkpoint], None]
    every: int


@dataclass(frozen=True)
class Stage:
    """What an SDS stage gives the runner: its record's name and config class, and how its
    runs are made (`start`: a new run of a request; `restore`: the modules of a resumable
    checkpoint, with `cfg`, source and device, and a fresh optimizer) and optimized."""

    name: str
    config: type
    start: Callable[[Request], SDSRun]
    restore: Callable[[Any, Checkpoint, str, str], SDSRun]
    optimize: Callable[[SDSRun, Request, Progress | None, OnSave | None, int], SDSRun]


def run(
    stage: Stage, request: Request, progress: Progress | None = None, saving: Saving | None = None
) -> Checkpoint:
    """The checkpoint of the stage's run of `request` (see the module's docstring)."""
    if request.resume is None:
        state = stage.start(request)
    else:
        state = restored(stage, request.cfg, request.resume, request.source, request.device)
    if request.guide is not None:  # encoded once, for the whole run
        pixel = request.pixel_prior.model if request.pixel_prior is not None else None
        state.references = request.guide.encoded(request.prior.model, pixel)
    every = saving.every if saving is not None else 0
    on_save = None if saving is None else lambda r: saving.write(r.checkpoint(with_optimizer=True))
    state = stage.optimize(state, request, progress, on_save, every)
    return state.checkpoint(with_optimizer=bool(every))


def restored(stage: Stage, cfg, checkpoint: Checkpoint, source: str, device: str = "cpu"):
    """The run a resumable checkpoint of `stage` was saved from, to continue with `cfg` (None:
    its recorded config): its modules and its optimizer's state."""
    if cfg is None:
        cfg = recorded_config(checkpoint, source, stage.name, stage.config)
    state = stage.restore(cfg, checkpoint, source, device)
    record = checkpoint.manifest.optimizer
    unpack_optimizer(state.optimizer, state.parameters(), record, checkpoint.tensors, source)
    return state


def new_fields(request: Request, earlier: tuple[StageRecord, ...] = ()) -> dict[str, Any]:
    """The `SDSRun` fields of a new run of `request` (`earlier`: its input's lineage)."""
    return {
        "prompt": request.prompt,
        "negative_prompt": request.negative_prompt,
        "seed": request.seed,
        "prior_ref": request.prior.ref,
        "earlier": earlier,
    }


def resumed_fields(manifest: Manifest) -> dict[str, Any]:
    """The `SDSRun` fields a resumed run takes from its checkpoint's manifest: prompt, negative
    prompt, seed, prior, the lineage before its own record, and where that record stands."""
    last = manifest.lineage[-1]
    return {
        "prompt": manifest.prompt,
        "negative_prompt": manifest.negative_prompt,
        "seed": manifest.seed or 0,
        "prior_ref": manifest.prior,
        "earlier": manifest.lineage[:-1],
        "iteration": last.iterations,
        "seconds": last.seconds,
    }

"""The campaign's worker: one run of the plan, in the process `start` detaches.

It continues the run from the furthest of its exact state and the repository's resume point
(or begins it as the plan says), trains it to the plan's steps, saves every `save_minutes` and
on SIGTERM, runs training.checks every `accept_every` steps on the moving average, and writes
all of it to the run's log as JSON lines.
"""

import time
from dataclasses import asdict, fields, replace

import torch

from m3d.errors import InputError
from m3d.formats.atomic import atomic_write
from m3d.formats.checkpoint import Checkpoint, checkpoint_to_bytes, read_checkpoint_file
from m3d.priors.builtin.model import load_builtin_prior
from m3d.stages.loop import INTERRUPTIONS
from m3d.stages.progress import ProgressEvent
from training.begin import Start, new_run
from training.checks import alarms, quick_checks
from training.resume_point import expand
from training.run import TrainingRun, from_checkpoint, grown, train

LOG_EVERY = 50
"""Steps between progress lines in the log."""


def work(name: str, plan, files) -> None:
    """Train run `name` of `plan` (a training.campaign.Plan) with its files (RunFiles)."""
    torch.set_num_threads(1)
    run, origin = begin(plan, files)
    files.record(event="began", origin=origin, step=run.iteration, total=run.recipe.cfg.steps)
    if plan.kind != "vae" and _grows(plan, run.recipe):  # the plan asks for what it lacks
        run = grown(run, plan.camera, plan.reference, plan.branch_lr_scale)
        files.record(
            event="grown",
            step=run.iteration,
            camera=plan.camera,
            reference=plan.reference,
            branch_lr_scale=run.recipe.cfg.branch_lr_scale,
        )
    if plan.train and retuned(run, plan.train):
        files.record(event="retuned", step=run.iteration, **plan.train)
    saved = {"step": None}

    def save(current: TrainingRun) -> None:
        atomic_write(files.state, checkpoint_to_bytes(current.checkpoint()), overwrite=True)
        saved["step"] = current.iteration
        files.record(event="saved", step=current.iteration)

    progress = LoggedProgress(files, run, plan.accept_every)
    try:
        train(run, progress, on_save=save, save_seconds=60 * plan.save_minutes)
    except INTERRUPTIONS:
        files.record(event="stopped", step=run.iteration, saved=saved["step"])
        return
    if saved["step"] != run.iteration:
        save(run)
    files.record(event="finished", step=run.iteration, checks=checks_of(run))


def retuned(run: TrainingRun, settings: dict) -> bool:
    """Whether the run's recipe config changed to `settings` (recipe config fields whose
    values the run trains on from its next step, as its later saves record); fields that
    shape the model or the optimizer are the plan's own keys, not these."""
    cfg = run.recipe.cfg
    fixed = {"steps", "seed", "lr", "branch_lr_scale", "ema", "reference_only"}
    known = {f.name for f in fields(cfg)} - fixed
    if unknown := sorted(set(settings) - known):
        raise InputError(f"train.{unknown[0]}: not a setting a run can change as it goes")
    if all(asdict(cfg)[k] == v for k, v in settings.items()):
        return False
    run.recipe.cfg = replace(cfg, **settings)
    return True


def _grows(plan, recipe) -> bool:
    prior, scale = recipe.prior, plan.branch_lr_scale
    return (
        (plan.camera and not prior.camera_aware)
        or (plan.reference and not prior.image_conditioned)
        or (scale is not None and scale != recipe.cfg.branch_lr_scale)
    )


def begin(plan, files, pool_maker=None) -> tuple[TrainingRun, str]:
    """The run and where it came from: its state, the repository's resume point (whichever is
    further; the state on a tie), or a fresh start (`pool_maker`: LatentRecipe's)."""
    found = []
    if files.state.is_file():
        found.append((read_checkpoint_file(files.state, ("prior",)), str(files.state)))
    if files.point.is_file():
        found.append((expand(read_checkpoint_file(files.point, ("prior",))), str(files.point)))
    pools = files.folder.parent / "pools"
    if found:
        checkpoint, source = max(found, key=lambda item: _step(item[0]))  # first of a tie
        run = from_checkpoint(
            checkpoint,
            source,
            pool_reporter(files),
            steps=plan.steps,
            pool_cache=pools,
            pool_maker=pool_maker,
        )
        return run, source
    start = Start(
        seed=plan.seed,
        steps=plan.steps,
        focal_range=plan.focal_range,
        widths=plan.widths,
        pool_cache=str(pools),
        init_path=plan.init,
        mix=plan.mix,
        camera=plan.camera,
        reference=plan.reference,
        branch_lr_scale=plan.branch_lr_scale,
    )
    return new_run(plan.kind, start, pool_reporter(files), pool_maker), "new"


def _step(checkpoint: Checkpoint) -> int:
    return checkpoint.manifest.lineage[-1].iterations


def pool_reporter(files):
    def report(done: int, total: int) -> None:
        if done == total or done % max(1, total // 10) == 0:
            files.record(event="pool", rendered=done, of=total)

    return report


def checks_of(run: TrainingRun) -> dict[str, float]:
    """training.checks on the run's moving average (its shipped weights), as it stands."""
    prior = load_builtin_prior(run.checkpoint(), "the run")
    with torch.no_grad():
        return quick_checks(prior)


class LoggedProgress:
    """Progress as log lines every LOG_EVERY steps (the mean of each of the step's metrics:
    its loss, and an image-conditioned prior's `fit`, a part of it; speed), and the checks."""

    def __init__(self, files, run: TrainingRun, check_every: int) -> None:
        self.files, self.run, self.check_every = files, run, check_every
        self.metrics: list[dict[str, float]] = []
        self.since = time.monotonic()

    def __call__(self, event: ProgressEvent) -> None:
        self.metrics.append({"loss": float("nan")} | dict(event.metrics))
        if event.step % LOG_EVERY == 0 or event.step == event.total:
            rate = len(self.metrics) / max(time.monotonic() - self.since, 1e-9)
            means = {
                k: sum(float(m.get(k, float("nan"))) for m in self.metrics) / len(self.metrics)
                for k in self.metrics[-1]
            }
            self.files.record(step=event.step, total=event.total, **means, rate=rate)
            self.metrics, self.since = [], time.monotonic()
        if self.check_every and event.step % self.check_every == 0:
            began = time.monotonic()
            scores = checks_of(self.run)
            earlier = [e["checks"] for e in self.files.entries() if "checks" in e]
            self.files.record(step=event.step, checks=scores, seconds=time.monotonic() - began)
            for alarm in alarms(earlier, scores):
                self.files.record(event="alarm", step=event.step, alarm=alarm)
            self.since = time.monotonic()  # the check's time is not the training's speed

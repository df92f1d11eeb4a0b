"""The coarse stage: a hash-grid neural field optimized by score distillation (Magic3D §4.2).

Each iteration draws `batch` cameras and point lights from the config's distributions, renders
the field by volume rendering over occupancy-filtered samples, shades each view (albedo-only for
the first `albedo_warmup` of the run, then textureless or soft-lit), scores the views with SDS
using DreamFusion's view-dependent prompts (from a pixel prior as in the paper, or from a latent
one: the views are resized to the prior's image size and its encoder is differentiated), adds
the opacity regularizer and the surface regularizers (the tie between the predicted normals and
the density's own, DreamFusion's orientation loss; m3d.render.regularizers), and takes one
Adam step (the background at `background_lr_scale` times
the rate; a `random_background` share of the views is composited over random solid colours
instead, as the prior's training images are), in the loop that the stages share
(m3d.stages.sds_loop); `field_render` is the render that the edit stage reuses. Every random
draw of iteration k comes from a generator seeded by (seed, k), so a resumed run continues
exactly where an uninterrupted one would be. A field that collapses starts again with a derived
seed, and a run whose last attempt collapses is a failure (m3d.stages.collapse).

`resolve` turns what a caller gives (m3d.stages.request.Given: a prompt, options, a preset, a
prior, or a run to resume) into a checked request, with every rule of its inputs; `run` is the
stage (m3d.stages.runner): what `m3d coarse` and `m3d batch` call.
"""

import logging
from collections.abc import Callable
from dataclasses import dataclass

import torch

from m3d.fields.state import build_field, field_tensors, load_field, parameters
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import PriorRef, StageRecord
from m3d.render import regularizers
from m3d.render.backdrop import Backdrop
from m3d.render.volume import render_volume
from m3d.stages import request as inputs
from m3d.stages import runner, sds_loop
from m3d.stages.collapse import Collapse, check_points, collapse, ended_collapsed
from m3d.stages.config import CoarseConfig
from m3d.stages.guidance import guided
from m3d.stages.progress import Progress
from m3d.stages.request import Given, Request
from m3d.stages.runner import Saving
from m3d.stages.sds_loop import Rendered, SDSRun
from m3d.stages.structure import Anchor, structure_loss

log = logging.getLogger("m3d")


def resolve(given: Given) -> Request:
    """The coarse run `given` asks for: a new run of its prompt (the preset's config with the
    options given, the prior it names, else the builtin pixel prior), or the run saved in
    `given.resume`, continued with its own settings (only --iters may change)."""
    at = inputs.opened(given, "coarse", None, ("field",))
    not_resumed = {"seed": given.seed, "negative_prompt": given.negative_prompt}
    cfg = inputs.configured("coarse", CoarseConfig, given, at, **not_resumed)
    prior = inputs.stage_prior(given, at, "pixel", either=True)
    if at.resume is not None:
        prompt, negative, seed = inputs.resumed_prompt(given, at, "PROMPT")
    else:
        negative, seed = given.negative_prompt or "", given.seed or 0
        missing = "give a PROMPT, or --resume CKPT to continue a run"
        prompt = inputs.checked_prompt(given.prompt, prior, negative, missing)
    cfg, guide = guided(given, cfg, prior, at.source, resumed=at.resume is not None)
    return Request(
        cfg,
        prior,
        prompt,
        negative,
        seed,
        resume=at.resume,
        source=at.source,
        device=given.device,
        guide=guide,
    )


def run(
    request: Request, *, progress: Progress | None = None, saving: Saving | None = None
) -> Checkpoint:
    """The `field` checkpoint of a coarse run (m3d.stages.runner; `resolve` makes the
    request). The guidance is the config's, else the prior's for the coarse stage."""
    return runner.run(STAGE, request, progress, saving)


COLLAPSED = "coarse-collapsed"
"""The lineage record of a coarse attempt given up because its field collapsed."""
RESTART_SEED_STEP = 1_000_000
"""A restart's seed: the collapsed attempt's seed plus this (wrapped into 64-bit signed seeds)."""


def optimize_guarded(
    state: "CoarseRun",
    prior,
    progress: Progress | None = None,
    *,
    on_save: Callable[["CoarseRun"], None] | None = None,
    save_every: int = 0,
) -> "CoarseRun":
    """`optimize` to the end, checking the field's volume at the config's `collapse_checks`
    and at the end (m3d.stages.collapse); a field that has emptied or fills its bound starts
    again with a derived seed (at most `restarts` times), and the attempt given up is recorded
    in the lineage. The last attempt's collapse ends the run as a failure at that check
    (`keep_collapsed`: it runs to the end and is kept, recorded as collapsed). Returns the run
    that finished."""
    while True:
        cfg = state.cfg
        for at in check_points(cfg.collapse_checks, cfg.iters, state.iteration):
            optimize(state, prior, progress, stop=at, on_save=on_save, save_every=save_every)
            found = collapse(state.geometry, cfg)
            if found is None:
                if at == cfg.iters:
                    return state
                continue
            used = sum(r.stage == COLLAPSED for r in state.earlier)
            if used < cfg.restarts:
                state = restarted(state, found, used + 1)
                break
            if at == cfg.iters or not cfg.keep_collapsed:
                tried = f" after {used} restart{'s' * (used > 1)}" if used else ""
                return ended_collapsed(state, found, tried)
            log.warning("coarse: the field %s at iteration %d", found.describe(), at)


def restarted(state: "CoarseRun", found: Collapse, attempt: int) -> "CoarseRun":
    """A fresh run in place of a collapsed one: the next derived seed, the same config, and a
    lineage that records the attempt given up."""
    what, volume = found.what, found.volume
    seed = (state.seed + RESTART_SEED_STEP + 2**63) % 2**64 - 2**63
    message = "coarse: the field %s at iteration %d (volume %.3g); starting again with seed %d"
    restart = (what, state.iteration, volume, seed, attempt, state.cfg.restarts)
    log.warning(message + " (restart %d of %d)", *restart)
    record = StageRecord(
        COLLAPSED,
        {"seed": state.seed, "collapse": what, "volume": volume},
        state.iteration,
        state.seconds,
    )
    device = str(next(state.geometry.parameters()).device)
    fresh = start_run(state.prompt, state.cfg, seed, state.prior_ref, device, state.negative_prompt)
    fresh.earlier, fresh.references = (*state.earlier, record), state.references
    return fresh


@dataclass(kw_only=True)
class CoarseRun(SDSRun):
    """Everything an interrupted run needs to continue: modules, optimizer, iteration."""

    stage = "coarse"
    kind = "field"
    geometry: torch.nn.Module
    background: torch.nn.Module
    occupancy: object

    def tensors(self) -> dict[str, torch.Tensor]:
        return field_tensors(self.geometry, self.background, self.occupancy)

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        return parameters(self.geometry, self.background)


def start_run(
    prompt: str,
    cfg: CoarseConfig,
    seed: int,
    prior_ref: PriorRef | None,
    device: str = "cpu",
    negative_prompt: str = "",
) -> CoarseRun:
    """A new run (a config without a guidance scale takes the prior's when it optimizes)."""
    torch.manual_seed(seed)
    geometry, background, occupancy = build_field(cfg)
    geometry.to(device), background.to(device)
    return CoarseRun(
        prompt=prompt,
        negative_prompt=negative_prompt,
        cfg=cfg,
        seed=seed,
        prior_ref=prior_ref,
        geometry=geometry,
        background=background,
        occupancy=occupancy,
        optimizer=_optimizer(cfg, geometry, background),
    )


def _start(request: Request) -> CoarseRun:
    prompt, cfg = request.prompt, request.cfg
    ref, negative = request.prior.ref, request.negative_prompt
    return start_run(prompt, cfg, request.seed, ref, request.device, negative)


def _restore(cfg: CoarseConfig, checkpoint: Checkpoint, source: str, device: str) -> CoarseRun:
    geometry, background, occupancy = load_field(cfg, checkpoint.tensors, source)
    geometry.to(device), background.to(device)
    return CoarseRun(
        cfg=cfg,
        geometry=geometry,
        background=background,
        occupancy=occupancy,
        optimizer=_optimizer(cfg, geometry, background),
        **runner.resumed_fields(checkpoint.manifest),  # earlier: the attempts given up, if any
    )


def _optimize(run: CoarseRun, request: Request, progress, on_save, save_every) -> CoarseRun:
    model = request.prior.model
    return optimize_guarded(run, model, progress, on_save=on_save, save_every=save_every)


def _optimizer(cfg: CoarseConfig, geometry, background) -> torch.optim.Optimizer:
    return torch.optim.Adam(
        [
            {"params": list(geometry.parameters()), "lr": cfg.lr},
            {"params": list(background.parameters()), "lr": cfg.lr * cfg.background_lr_scale},
        ],
        eps=1e-15,
    )


def optimize(
    run: CoarseRun,
    prior,
    progress: Progress | None = None,
    stop: int | None = None,
    on_save: Callable[[CoarseRun], None] | None = None,
    save_every: int = 0,
) -> CoarseRun:
    """Iterate until `stop` (default cfg.iters); `on_save` every `save_every` iterations. The
    guidance, when the config leaves it open, is the prior's for the coarse stage."""
    cfg = run.cfg
    return optimize_field(
        run,
        prior,
        progress,
        FieldRender(cfg, cfg.resolution, cfg.opacity_weight, cfg.random_background),
        warmup=cfg.albedo_warmup * cfg.iters,
        stop=stop,
        on_save=on_save,
        save_every=save_every,
        guidance=prior.coarse_guidance_scale,
    )


@dataclass(frozen=True)
class FieldRender:
    """How a field run (coarse, edit) renders: volume-rendered at `resolution` with the
    occupancy grid, samples and bound of the coarse config `volume`, each view over a random
    solid colour with probability `random_background` (else the environment map), the opacity
    regularizer at `opacity_weight`, the coarse config's surface regularizers, an edit's
    structure term at `structure_weight` towards `anchor`, and the occupancy grid updated every
    `volume.occupancy_update_every` iterations unless `update_occupancy` is False."""

    volume: CoarseConfig
    resolution: int
    opacity_weight: float
    random_background: float = 0.0
    update_occupancy: bool = True
    anchor: Anchor | None = None  # an edit's structure term (m3d.stages.structure)
    structure_weight: float = 0.0


def optimize_field(
    run: CoarseRun,
    prior,
    progress: Progress | None,
    how: FieldRender,
    *,
    warmup: float = 0.0,
    stop: int | None = None,
    on_save: Callable[[CoarseRun], None] | None = None,
    save_every: int = 0,
    pixel_prior=None,
    guidance: float | None = None,
) -> CoarseRun:
    """The SDS loop over a field (coarse, and edit), rendered as `how` says, albedo only for the
    first `warmup` iterations; `pixel_prior` and `guidance` as in m3d.stages.sds_loop.optimize."""
    every = how.volume.occupancy_update_every

    def prepare(k: int, generator) -> None:
        if how.update_occupancy and k % every == 0 and k > 0:
            update_occupancy(run, generator)

    return sds_loop.optimize(
        run,
        prior,
        field_render(run, how),
        progress,
        prepare=prepare,
        warmup=warmup,
        stop=stop,
        on_save=on_save,
        save_every=save_every,
        pixel_prior=pixel_prior,
        guidance=guidance,
    )


TIE_SAMPLES = 4096
"""Samples a view batch's normal tie is measured at."""


def field_render(run: CoarseRun, how: FieldRender):
    """The render of a field run (coarse, edit) for the shared loop, as `how` says."""
    volume = how.volume

    def render(cameras, modes, mix, generator) -> Rendered:
        backdrop = Backdrop.draw(len(cameras), how.random_background, generator)
        out = render_volume(
            run.geometry,
            run.background,
            cameras,
            how.resolution,
            generator,
            run.occupancy,
            volume.samples_per_ray,
            volume.bound_radius,
            modes,
            mix,
            backdrop,
        )
        opacity = out.opacity.mean()
        metrics = {"opacity": float(opacity.detach()), "samples": float(out.samples)}
        loss = how.opacity_weight * opacity
        if volume.orientation_weight:
            orient = regularizers.orientation(out.packed)
            loss = loss + volume.orientation_weight * orient
            metrics["orientation"] = float(orient.detach())
        if volume.normal_tie_weight:
            step = 2 * volume.bound_radius / volume.hash_max_resolution
            density = run.geometry.density
            tie = regularizers.normal_tie(density, out.packed, TIE_SAMPLES, step, generator)
            loss = loss + volume.normal_tie_weight * tie
            metrics["normal_tie"] = float(tie.detach())
        if how.anchor is not None and how.structure_weight:
            held = structure_loss(run.geometry, how.anchor, generator)
            loss = loss + how.structure_weight * held
            metrics["structure"] = float(held.detach())
        return Rendered(out.images, loss, metrics)

    return render


def update_occupancy(run: CoarseRun, generator) -> None:
    """One occupancy-grid update from the run's current density."""
    run.occupancy.update(_density(run.geometry), generator)


def _density(geometry):
    device = next(geometry.parameters()).device
    return lambda points: geometry.density(points.to(device))


STAGE = runner.Stage("coarse", CoarseConfig, _start, _restore, _optimize)

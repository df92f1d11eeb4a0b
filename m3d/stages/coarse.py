"""The coarse stage: a hash-grid neural field optimized by score distillation (Magic3D §4.2).

Each iteration draws `batch` cameras and point lights from the config's distributions, renders
the field by volume rendering over occupancy-filtered samples, shades each view (albedo-only for
the first `albedo_warmup` of the run, then textureless or soft-lit), scores the views with SDS
using DreamFusion's view-dependent prompts (from a pixel prior as in the paper, or from a latent
one: the views are resized to the prior's image size and its encoder is differentiated), adds
the opacity regularizer, and takes one Adam step (the background at `background_lr_scale` times
the rate; a `random_background` share of the views is composited over random solid colours
instead, as the prior's training images are), in the loop that the stages share
(m3d.stages.sds_loop); `field_render` is the render that the edit stage reuses. Every random
draw of iteration k comes from a generator seeded by (seed, k), so a resumed run continues
exactly where an uninterrupted one would be.

`run` is the stage: what `m3d coarse` calls, with the same defaults and checks.
"""

import logging
from collections.abc import Callable
from dataclasses import dataclass

import torch

from m3d.fields.state import build_field, field_tensors, load_field, parameters
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import PriorRef, StageRecord
from m3d.formats.optim import unpack_optimizer
from m3d.render.backdrop import Backdrop
from m3d.render.volume import render_volume
from m3d.stages import sds_loop
from m3d.stages.config import CoarseConfig, check
from m3d.stages.progress import Progress
from m3d.stages.sds_loop import Rendered, SDSRun

log = logging.getLogger("m3d")


def run(
    prompt: str | None,
    cfg: CoarseConfig | None,
    prior,
    *,
    progress: Progress | None = None,
    resume: Checkpoint | None = None,
    on_save: Callable[[Checkpoint], None] | None = None,
    save_every: int = 0,
    seed: int = 0,
    negative_prompt: str = "",
    prior_ref: PriorRef | None = None,
    prior_name: str | None = None,
    device: str = "cpu",
    source: str = "<resume>",
) -> Checkpoint:
    """The `field` checkpoint of a coarse run for `prompt`, or of the run saved in `resume`
    (continued; `cfg`, if given, may only extend its `iters`). The prior works in pixels or in
    latents (`prior_name` is not needed by either). The guidance is `cfg`'s, else the prior's
    own. `on_save` gets a resumable checkpoint every `save_every` iterations and on
    Ctrl-C or SIGTERM; the result keeps the optimizer's state when the run saves as it goes."""
    if resume is not None:
        state = resume_run(resume, source, device, cfg)
        sds_loop.check_resumed_prompt(state, prompt, source, "PROMPT")
    else:
        missing = "give a PROMPT, or --resume CKPT to continue a run"
        prompt = sds_loop.check_prompt(prompt, prior, negative_prompt, missing)
        cfg = check(cfg or CoarseConfig())
        state = start_run(prompt, cfg, seed, prior_ref, device, negative_prompt)
    save = None if on_save is None else lambda r: on_save(r.checkpoint(with_optimizer=True))
    state = optimize_guarded(state, prior, progress, on_save=save, save_every=save_every)
    return state.checkpoint(with_optimizer=bool(save_every))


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
    """`optimize` to the end, checking the field's volume at the config's `collapse_checks`;
    a field that has emptied or fills its bound starts again with a derived seed (at most
    `restarts` times), and the attempt given up is recorded in the lineage. Returns the run
    that finished."""
    while True:
        cfg = state.cfg
        checks = sorted({round(f * cfg.iters) for f in cfg.collapse_checks})
        for at in [c for c in checks if c > state.iteration] + [None]:
            optimize(state, prior, progress, stop=at, on_save=on_save, save_every=save_every)
            if at is None:
                return state
            verdict = collapse(state)
            if verdict is None:
                continue
            used = sum(r.stage == COLLAPSED for r in state.earlier)
            if used >= cfg.restarts:
                log.warning("coarse: the field %s at iteration %d; no restarts left (--restarts)",
                            verdict[0], state.iteration)  # fmt: skip
                continue
            state = restarted(state, verdict, used + 1)
            break


def collapse(state: "CoarseRun") -> tuple[str, float] | None:
    """('emptied' or 'fills its bound', volume) when the field's occupied volume is outside the
    config's `collapse_volume`; None when it is not."""
    low, high = state.cfg.collapse_volume
    volume = occupied_volume(state.geometry, state.cfg)
    if volume < low:
        return "emptied", volume
    if volume > high:
        return "fills its bound", volume
    return None


def occupied_volume(geometry, cfg: CoarseConfig, resolution: int = 48) -> float:
    """Volume (world units cubed) of the bounding sphere where the density is above the
    automatic surface level, on a `resolution`-cubed grid."""
    from m3d.geometry.isosurface import auto_threshold

    device = next(geometry.parameters()).device
    r = cfg.bound_radius
    axis = torch.linspace(-r, r, resolution, device=device)
    points = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        dense = geometry.density(points) > auto_threshold(cfg.samples_per_ray)
    inside = points.norm(dim=-1) < r
    return float((dense & inside).sum()) * (2 * r / (resolution - 1)) ** 3


def restarted(state: "CoarseRun", verdict: tuple[str, float], attempt: int) -> "CoarseRun":
    """A fresh run in place of a collapsed one: the next derived seed, the same config, and a
    lineage that records the attempt given up."""
    what, volume = verdict
    seed = (state.seed + RESTART_SEED_STEP + 2**63) % 2**64 - 2**63
    log.warning(
        "coarse: the field %s at iteration %d (volume %.3g); starting again with seed %d "
        "(restart %d of %d)", what, state.iteration, volume, seed, attempt, state.cfg.restarts,
    )  # fmt: skip
    record = StageRecord(
        COLLAPSED,
        {"seed": state.seed, "collapse": what, "volume": volume},
        state.iteration,
        state.seconds,
    )
    device = str(next(state.geometry.parameters()).device)
    fresh = start_run(state.prompt, state.cfg, seed, state.prior_ref, device, state.negative_prompt)
    fresh.earlier = (*state.earlier, record)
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


def recorded_config(checkpoint: Checkpoint, source: str) -> CoarseConfig:
    """The config of the run a resumable field checkpoint was saved from."""
    return sds_loop.recorded_config(checkpoint, source, "coarse", CoarseConfig)


def resume_run(
    checkpoint: Checkpoint, source: str, device: str = "cpu", cfg: CoarseConfig | None = None
) -> CoarseRun:
    """The run a resumable field checkpoint was saved from (`cfg` may extend its iters)."""
    manifest = checkpoint.manifest
    cfg = sds_loop.resumed_config(recorded_config(checkpoint, source), cfg, source)
    geometry, background, occupancy = load_field(cfg, checkpoint.tensors, source)
    geometry.to(device), background.to(device)
    optimizer = _optimizer(cfg, geometry, background)
    params = parameters(geometry, background)
    unpack_optimizer(optimizer, params, manifest.optimizer, checkpoint.tensors, source)
    return CoarseRun(
        cfg=cfg,
        geometry=geometry,
        background=background,
        occupancy=occupancy,
        optimizer=optimizer,
        **sds_loop.resumed_fields(manifest),  # earlier: the attempts given up, if any
    )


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
    cfg = run.cfg = sds_loop.with_guidance(run.cfg, prior, "coarse_guidance_scale")
    return optimize_field(
        run, prior, progress, volume=cfg, resolution=cfg.resolution,
        opacity_weight=cfg.opacity_weight, warmup=cfg.albedo_warmup * cfg.iters,
        random_background=cfg.random_background,
        stop=stop, on_save=on_save, save_every=save_every,
    )  # fmt: skip


def optimize_field(
    run: CoarseRun,
    prior,
    progress: Progress | None = None,
    *,
    volume: CoarseConfig,
    resolution: int,
    opacity_weight: float,
    warmup: float = 0.0,
    random_background: float = 0.0,
    update_occupancy_grid: bool = True,
    stop: int | None = None,
    on_save: Callable[[CoarseRun], None] | None = None,
    save_every: int = 0,
    pixel_prior=None,
) -> CoarseRun:
    """The SDS loop over a field (coarse, and edit): rendered at `resolution` with the volume
    settings of `volume`, its occupancy grid updated every `volume.occupancy_update_every`
    iterations (unless told not to), albedo only for the first `warmup` iterations, each view
    over a random solid colour with probability `random_background`; `pixel_prior` as in
    m3d.stages.sds_loop.optimize."""

    def prepare(k: int, generator) -> None:
        if update_occupancy_grid and k % volume.occupancy_update_every == 0 and k > 0:
            update_occupancy(run, generator)

    render = field_render(run, resolution, volume, opacity_weight, random_background)
    return sds_loop.optimize(
        run,
        prior,
        render,
        progress,
        prepare=prepare,
        warmup=warmup,
        stop=stop,
        on_save=on_save,
        save_every=save_every,
        pixel_prior=pixel_prior,
    )


def field_render(
    run: CoarseRun,
    resolution: int,
    volume: CoarseConfig,
    opacity_weight: float,
    random_background: float = 0.0,
):
    """The render of a field run (coarse, edit) for the shared loop: its field volume-rendered at
    `resolution` with the occupancy grid, samples and bound of the coarse config `volume`, each
    view over a random solid colour with probability `random_background` (else the environment
    map), and the opacity regularizer at `opacity_weight`."""

    def render(cameras, modes, mix, generator) -> Rendered:
        backdrop = Backdrop.draw(len(cameras), random_background, generator)
        out = render_volume(
            run.geometry,
            run.background,
            cameras,
            resolution,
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
        return Rendered(out.images, opacity_weight * opacity, metrics)

    return render


def update_occupancy(run: CoarseRun, generator) -> None:
    """One occupancy-grid update from the run's current density."""
    run.occupancy.update(_density(run.geometry), generator)


def _density(geometry):
    device = next(geometry.parameters()).device
    return lambda points: geometry.density(points.to(device))

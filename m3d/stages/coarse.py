"""The coarse stage: a hash-grid neural field optimized by score distillation (Magic3D §4.2).

Each iteration draws `batch` cameras and point lights from the config's distributions, renders
the field by volume rendering over occupancy-filtered samples, shades each view (albedo-only for
the first `albedo_warmup` of the run, then textureless or soft-lit), scores the views with SDS
from a pixel prior using DreamFusion's view-dependent prompts, adds the opacity regularizer, and
takes one Adam step (the background at `background_lr_scale` times the rate). Every random draw
of iteration k comes from a generator seeded by (seed, k), so a resumed run continues exactly
where an uninterrupted one would be.
"""

from collections.abc import Callable
from dataclasses import dataclass

import torch

from m3d.fields.state import build_field, field_tensors, load_field, parameters
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, PriorRef, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors.protocol import view_prompts
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from m3d.render.cameras import sample_cameras
from m3d.render.volume import render_volume
from m3d.stages.config import CoarseConfig, config_from_dict, config_to_dict
from m3d.stages.loop import iterate
from m3d.stages.progress import Progress


@dataclass
class CoarseRun:
    """Everything an interrupted run needs to continue: modules, optimizer, iteration."""

    prompt: str
    negative_prompt: str
    cfg: CoarseConfig
    seed: int
    prior_ref: PriorRef
    geometry: torch.nn.Module
    background: torch.nn.Module
    occupancy: object
    optimizer: torch.optim.Optimizer
    iteration: int = 0
    seconds: float = 0.0

    def checkpoint(self, with_optimizer: bool = True) -> Checkpoint:
        tensors = field_tensors(self.geometry, self.background, self.occupancy)
        record = None
        if with_optimizer:
            params = parameters(self.geometry, self.background)
            record, optim_tensors = pack_optimizer(self.optimizer, params)
            tensors |= optim_tensors
        stage = StageRecord("coarse", config_to_dict(self.cfg), self.iteration, self.seconds)
        manifest = Manifest(
            kind="field",
            prompt=self.prompt,
            negative_prompt=self.negative_prompt,
            prior=self.prior_ref,
            seed=self.seed,
            lineage=(stage,),
            optimizer=record,
        )
        return Checkpoint(manifest, tensors)


def start_run(
    prompt: str,
    cfg: CoarseConfig,
    seed: int,
    prior_ref: PriorRef,
    device: str = "cpu",
    negative_prompt: str = "",
) -> CoarseRun:
    torch.manual_seed(seed)
    geometry, background, occupancy = build_field(cfg)
    geometry.to(device), background.to(device)
    return CoarseRun(
        prompt,
        negative_prompt,
        cfg,
        seed,
        prior_ref,
        geometry,
        background,
        occupancy,
        _optimizer(cfg, geometry, background),
    )


def resume_run(checkpoint: Checkpoint, source: str, device: str = "cpu", iters=None) -> CoarseRun:
    """The run a resumable field checkpoint was saved from (`iters` extends it)."""
    from m3d.errors import InputError

    manifest = checkpoint.manifest
    if manifest.optimizer is None or not manifest.lineage:
        raise InputError(f"{source}: not resumable (written without optimizer state)")
    record = manifest.lineage[-1]
    cfg = config_from_dict(CoarseConfig, record.config, source)
    if iters is not None:
        from dataclasses import replace

        cfg = replace(cfg, iters=iters)
    geometry, background, occupancy = load_field(cfg, checkpoint.tensors, source)
    geometry.to(device), background.to(device)
    optimizer = _optimizer(cfg, geometry, background)
    params = parameters(geometry, background)
    unpack_optimizer(optimizer, params, manifest.optimizer, checkpoint.tensors, source)
    return CoarseRun(
        manifest.prompt,
        manifest.negative_prompt,
        cfg,
        manifest.seed or 0,
        manifest.prior,
        geometry,
        background,
        occupancy,
        optimizer,
        record.iterations,
        record.seconds,
    )


def _optimizer(cfg: CoarseConfig, geometry, background) -> torch.optim.Optimizer:
    return torch.optim.Adam(
        [
            {"params": list(geometry.parameters()), "lr": cfg.lr},
            {"params": list(background.parameters()), "lr": cfg.lr * cfg.background_lr_scale},
        ],
        eps=1e-15,
    )


def sds_config(cfg: CoarseConfig) -> SDSConfig:
    return SDSConfig(cfg.guidance_scale, TimestepRange(tuple(cfg.t_range)), cfg.weighting)


def optimize(
    run: CoarseRun,
    prior,
    progress: Progress,
    stop: int | None = None,
    on_save: Callable[[CoarseRun], None] | None = None,
    save_every: int = 0,
) -> CoarseRun:
    """Iterate until `stop` (default cfg.iters); `on_save` every `save_every` iterations."""
    cfg, guidance = run.cfg, sds_config(run.cfg)

    def step(k: int, generator) -> dict[str, float]:
        if k % cfg.occupancy_update_every == 0 and k > 0:
            run.occupancy.update(_density(run.geometry), generator)
        return _step(run, prior, guidance, generator)

    return iterate(run, cfg.iters, step, progress, stop=stop, on_save=on_save, save_every=save_every)


def _density(geometry):
    device = next(geometry.parameters()).device
    return lambda points: geometry.density(points.to(device))


def _step(run: CoarseRun, prior, guidance: SDSConfig, generator) -> dict[str, float]:
    cfg = run.cfg
    cameras = sample_cameras(cfg.batch, cfg, generator)
    if run.iteration < cfg.albedo_warmup * cfg.iters:
        modes, mix = ("albedo",) * cfg.batch, torch.zeros(cfg.batch)
    else:
        mix = torch.rand(cfg.batch, generator=generator)  # the soft mode's amount of shading
        textureless = torch.rand(cfg.batch, generator=generator) < cfg.textureless_prob
        modes = tuple("textureless" if t else "soft" for t in textureless.tolist())
    out = render_volume(
        run.geometry,
        run.background,
        cameras,
        cfg.resolution,
        generator,
        run.occupancy,
        cfg.samples_per_ray,
        cfg.bound_radius,
        modes,
        mix,
    )
    images = out.images.permute(0, 3, 1, 2)
    prompts = view_prompts(run.prompt, cameras.view_labels())
    negative = [run.negative_prompt] * cfg.batch
    scored = sds(prior, images, prompts, guidance, generator, negative, run.iteration)
    opacity = out.opacity.mean()
    loss = scored.loss + cfg.opacity_weight * opacity
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    run.optimizer.step()
    return {
        "sds_grad2": float(scored.gradient.square().mean()),
        "opacity": float(opacity.detach()),
        "samples": float(out.samples),
    }

"""The fine stage: a DMTet mesh and its volume texture optimized by score distillation from a
latent prior (Magic3D §4.2).

Each iteration extracts the mesh with differentiable marching tetrahedra, draws `batch` close-up
cameras and point lights, rasterizes the mesh at high resolution with the texture queried at
each pixel's 3D point over the coarse environment map (kept, not optimized), scores the views
with SDS from a latent prior (gradients through its encoder), adds the normal-consistency
regularizer, and takes one Adam step on the SDF, the deformation and the texture. Every random
draw of iteration k comes from a generator seeded by (seed, k), so a resumed run continues
exactly where an uninterrupted one would be.
"""

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from m3d.errors import InputError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, PriorRef, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.geometry.mesh_ops import normal_consistency
from m3d.priors.protocol import view_prompts
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from m3d.render.cameras import sample_cameras
from m3d.render.raster import edge_topology
from m3d.render.surface import render_surface
from m3d.stages.config import RefineConfig, config_from_dict, config_to_dict
from m3d.stages.mesh_state import MeshModel, load_mesh_model, mesh_tensors, parameters
from m3d.stages.loop import iterate
from m3d.stages.progress import Progress


@dataclass
class RefineRun:
    """Everything an interrupted run needs to continue: modules, optimizer, iteration."""

    prompt: str
    negative_prompt: str
    cfg: RefineConfig
    seed: int
    prior_ref: PriorRef | None
    model: MeshModel
    optimizer: torch.optim.Optimizer
    earlier: tuple[StageRecord, ...]  # the lineage of the input (coarse, extract, ...)
    iteration: int = 0
    seconds: float = 0.0

    def checkpoint(self, with_optimizer: bool = True) -> Checkpoint:
        tensors = mesh_tensors(self.model)
        record = None
        if with_optimizer:
            record, optim_tensors = pack_optimizer(self.optimizer, parameters(self.model))
            tensors |= optim_tensors
        stage = StageRecord("refine", config_to_dict(self.cfg), self.iteration, self.seconds)
        manifest = Manifest(
            kind="dmtet",
            prompt=self.prompt,
            negative_prompt=self.negative_prompt,
            prior=self.prior_ref,
            seed=self.seed,
            lineage=(*self.earlier, stage),
            optimizer=record,
        )
        return Checkpoint(manifest, tensors)


def start_run(
    checkpoint: Checkpoint,
    source: str,
    cfg: RefineConfig,
    seed: int,
    prior_ref: PriorRef | None,
    device: str = "cpu",
    prompt: str | None = None,
    negative_prompt: str | None = None,
) -> RefineRun:
    """A new refine run on the mesh of a `dmtet` checkpoint (extracted, or refined before)."""
    manifest = checkpoint.manifest
    model = load_mesh_model(manifest, checkpoint.tensors, source).to(device)
    prompt = prompt or manifest.prompt
    if not prompt:
        raise InputError(f"{source}: the checkpoint has no prompt; pass --prompt")
    negative = manifest.negative_prompt if negative_prompt is None else negative_prompt
    return RefineRun(
        prompt, negative, cfg, seed, prior_ref, model, _optimizer(cfg, model), manifest.lineage
    )


def resume_run(checkpoint: Checkpoint, source: str, device: str = "cpu", iters=None) -> RefineRun:
    """The run a resumable refine checkpoint was saved from (`iters` extends it)."""
    manifest = checkpoint.manifest
    last = manifest.lineage[-1] if manifest.lineage else None
    if manifest.optimizer is None or last is None or last.stage != "refine":
        raise InputError(f"{source}: not a resumable refine run (written without optimizer state)")
    cfg = config_from_dict(RefineConfig, last.config, source)
    cfg = cfg if iters is None else replace(cfg, iters=iters)
    model = load_mesh_model(manifest, checkpoint.tensors, source).to(device)
    optimizer = _optimizer(cfg, model)
    unpack_optimizer(optimizer, parameters(model), manifest.optimizer, checkpoint.tensors, source)
    return RefineRun(
        manifest.prompt,
        manifest.negative_prompt,
        cfg,
        manifest.seed or 0,
        manifest.prior,
        model,
        optimizer,
        manifest.lineage[:-1],
        last.iterations,
        last.seconds,
    )


def _optimizer(cfg: RefineConfig, model: MeshModel) -> torch.optim.Optimizer:
    model.background.requires_grad_(False)  # the coarse environment map is kept
    named = parameters(model)
    texture = [p for name, p in named.items() if name.startswith("material.")]
    geometry = [p for name, p in named.items() if not name.startswith("material.")]
    groups = [{"params": geometry}, {"params": texture, "lr": cfg.texture_lr}]
    return torch.optim.Adam(groups, lr=cfg.lr, eps=1e-15)


def sds_config(cfg: RefineConfig) -> SDSConfig:
    return SDSConfig(cfg.guidance_scale, TimestepRange(tuple(cfg.t_range)), cfg.weighting)


def optimize(
    run: RefineRun,
    prior,
    progress: Progress,
    stop: int | None = None,
    on_save: Callable[[RefineRun], None] | None = None,
    save_every: int = 0,
) -> RefineRun:
    """Iterate until `stop` (default cfg.iters); `on_save` every `save_every` iterations."""
    guidance = sds_config(run.cfg)
    step = lambda k, generator: _step(run, prior, guidance, generator)  # noqa: E731
    return iterate(run, run.cfg.iters, step, progress, stop=stop, on_save=on_save, save_every=save_every)


def _step(run: RefineRun, prior, guidance: SDSConfig, generator) -> dict[str, float]:
    cfg, model = run.cfg, run.model
    surface = model.dmtet.surface()
    if len(surface.faces) == 0:
        raise RuntimeError(
            f"refine: the mesh vanished at iteration {run.iteration}; lower --guidance-scale or "
            "the learning rate, or resume from an earlier save"
        )
    cameras = sample_cameras(cfg.batch, cfg, generator)
    mix = torch.rand(cfg.batch, generator=generator)  # the soft mode's amount of shading
    textureless = torch.rand(cfg.batch, generator=generator) < cfg.textureless_prob
    modes = tuple("textureless" if t else "soft" for t in textureless.tolist())
    topology = edge_topology(surface.faces)
    out = render_surface(
        surface.vertices,
        surface.faces,
        model.material,
        model.background,
        cameras,
        cfg.resolution,
        modes,
        mix,
        topology,
    )
    images = out.images.permute(0, 3, 1, 2)
    prompts = view_prompts(run.prompt, cameras.view_labels())
    negative = [run.negative_prompt] * cfg.batch
    scored = sds(prior, images, prompts, guidance, generator, negative, run.iteration)
    smoothness = normal_consistency(surface.vertices, surface.faces, topology)
    loss = scored.loss + cfg.normal_consistency_weight * smoothness
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    run.optimizer.step()
    return {
        "sds_grad2": float(scored.gradient.square().mean()),
        "normal_consistency": float(smoothness.detach()),
        "faces": float(len(surface.faces)),
    }

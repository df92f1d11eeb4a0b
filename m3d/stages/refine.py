"""The fine stage: a DMTet mesh and its volume texture optimized by score distillation from a
latent prior (Magic3D §4.2).

Each iteration extracts the mesh with differentiable marching tetrahedra, draws `batch` close-up
cameras and point lights, rasterizes the mesh at high resolution with the texture queried at
each pixel's 3D point over the coarse environment map (kept, not optimized; a
`random_background` share of the views over random solid colours instead), scores the views
with SDS from a latent prior (gradients through its encoder; a pixel prior given beside it adds
its SDS on the views resized to its size), adds the normal-consistency
regularizer, and takes one Adam step on the SDF, the deformation and the texture, in the loop
that coarse and refine share (m3d.stages.sds_loop). Every random draw of iteration k comes from
a generator seeded by (seed, k), so a resumed run continues exactly where an uninterrupted one
would be.

`run` is the stage: what `m3d refine` calls, with the same defaults and checks (a field
checkpoint is extracted first; prompt, negative prompt and seed default to the input's).
"""

from collections.abc import Callable
from dataclasses import dataclass

import torch

from m3d.errors import InputError, M3dError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import PriorRef
from m3d.formats.optim import unpack_optimizer
from m3d.geometry.mesh_ops import normal_consistency
from m3d.render.backdrop import Backdrop
from m3d.render.raster import edge_topology
from m3d.render.surface import render_surface
from m3d.stages import sds_loop
from m3d.stages.config import ExtractConfig, RefineConfig, check
from m3d.stages.mesh_state import MeshModel, load_mesh_model, mesh_tensors, parameters
from m3d.stages.progress import Progress
from m3d.stages.sds_loop import Rendered, SDSRun


def run(
    checkpoint: Checkpoint | None,
    cfg: RefineConfig | None,
    prior,
    *,
    progress: Progress | None = None,
    resume: Checkpoint | None = None,
    on_save: Callable[[Checkpoint], None] | None = None,
    save_every: int = 0,
    extract: ExtractConfig | None = None,
    prompt: str | None = None,
    negative_prompt: str | None = None,
    seed: int | None = None,
    prior_ref: PriorRef | None = None,
    prior_name: str | None = None,
    pixel_prior=None,
    pixel_prior_name: str = "",
    device: str = "cpu",
    source: str = "<stdin>",
) -> Checkpoint:
    """The refined `dmtet` checkpoint of `checkpoint` (a dmtet checkpoint, or a field one,
    extracted first with `extract`), or of the run saved in `resume` (continued; `cfg`, if given,
    may only extend its `iters`). Prompt, negative prompt and seed default to the input's; the
    guidance is `cfg`'s, else the prior's own; `pixel_prior` (if given) scores the views too, at
    the config's `pixel_weight`. `on_save` as in m3d.stages.coarse.run."""
    sds_loop.check_prior(prior, "latent", "refine", prior_name)
    if resume is not None:
        if checkpoint is not None:
            raise InputError("give INPUT or --resume CKPT, not both")
        state = resume_run(resume, source, device, cfg)
        sds_loop.check_resumed_prompt(state, prompt, source, "--prompt")
        state.cfg = sds_loop.with_pixel_prior(
            state.cfg, prior, pixel_prior, state.prompt, state.negative_prompt,
            pixel_prior_name, resumed=source,
        )  # fmt: skip
    else:
        checkpoint = _dmtet_of(checkpoint, extract, source)
        manifest = checkpoint.manifest
        negative = manifest.negative_prompt if negative_prompt is None else negative_prompt
        missing = f"{source}: the checkpoint has no prompt; pass --prompt"
        prompt = sds_loop.check_prompt(prompt or manifest.prompt, prior, negative, missing)
        cfg = check(cfg or RefineConfig())
        cfg = sds_loop.with_pixel_prior(cfg, prior, pixel_prior, prompt, negative, pixel_prior_name)
        seed = (manifest.seed or 0) if seed is None else seed
        state = start_run(checkpoint, source, cfg, seed, prior_ref, device, prompt, negative)
    save = None if on_save is None else lambda r: on_save(r.checkpoint(with_optimizer=True))
    optimize(state, prior, progress, on_save=save, save_every=save_every, pixel_prior=pixel_prior)
    return state.checkpoint(with_optimizer=bool(save_every))


def _dmtet_of(checkpoint: Checkpoint, extract: ExtractConfig | None, source: str) -> Checkpoint:
    """A dmtet input as it is; a field input extracted first, with `extract`."""
    from m3d.stages import extract as extraction

    if checkpoint.manifest.kind == "field":
        return extraction.run(checkpoint, extract or ExtractConfig(), source=source)
    if extract is not None:
        raise InputError(
            f"{source}: is already a dmtet checkpoint; --grid and --threshold apply to a "
            "field checkpoint"
        )
    return checkpoint


@dataclass(kw_only=True)
class RefineRun(SDSRun):
    """Everything an interrupted run needs to continue: modules, optimizer, iteration."""

    stage = "refine"
    kind = "dmtet"
    model: MeshModel

    def tensors(self) -> dict[str, torch.Tensor]:
        return mesh_tensors(self.model)

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        return parameters(self.model)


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
        prompt=prompt,
        negative_prompt=negative,
        cfg=cfg,
        seed=seed,
        prior_ref=prior_ref,
        model=model,
        optimizer=_optimizer(cfg, model),
        earlier=manifest.lineage,
    )


def recorded_config(checkpoint: Checkpoint, source: str) -> RefineConfig:
    """The config of the run a resumable refine checkpoint was saved from."""
    return sds_loop.recorded_config(checkpoint, source, "refine", RefineConfig)


def resume_run(
    checkpoint: Checkpoint, source: str, device: str = "cpu", cfg: RefineConfig | None = None
) -> RefineRun:
    """The run a resumable refine checkpoint was saved from (`cfg` may extend its iters)."""
    manifest = checkpoint.manifest
    cfg = sds_loop.resumed_config(recorded_config(checkpoint, source), cfg, source)
    model = load_mesh_model(manifest, checkpoint.tensors, source).to(device)
    optimizer = _optimizer(cfg, model)
    unpack_optimizer(optimizer, parameters(model), manifest.optimizer, checkpoint.tensors, source)
    return RefineRun(cfg=cfg, model=model, optimizer=optimizer, **sds_loop.resumed_fields(manifest))


def _optimizer(cfg: RefineConfig, model: MeshModel) -> torch.optim.Optimizer:
    model.background.requires_grad_(False)  # the coarse environment map is kept
    named = parameters(model)
    texture = [p for name, p in named.items() if name.startswith("material.")]
    geometry = [p for name, p in named.items() if not name.startswith("material.")]
    groups = [{"params": geometry}, {"params": texture, "lr": cfg.texture_lr}]
    return torch.optim.Adam(groups, lr=cfg.lr, eps=1e-15)


def optimize(
    run: RefineRun,
    prior,
    progress: Progress | None = None,
    stop: int | None = None,
    on_save: Callable[[RefineRun], None] | None = None,
    save_every: int = 0,
    pixel_prior=None,
) -> RefineRun:
    """Iterate until `stop` (default cfg.iters); `on_save` every `save_every` iterations;
    `pixel_prior` scores the views too at the config's `pixel_weight`."""
    cfg, model = run.cfg, run.model

    def render(cameras, modes, mix, generator) -> Rendered:
        surface = model.dmtet.surface()
        if len(surface.faces) == 0:
            raise M3dError(
                f"refine: the mesh vanished at iteration {run.iteration + 1}; lower "
                "--guidance-scale or the learning rate, or resume from an earlier save"
            )
        topology = edge_topology(surface.faces)
        backdrop = Backdrop.draw(len(cameras), cfg.random_background, generator)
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
            backdrop,
        )
        smoothness = normal_consistency(surface.vertices, surface.faces, topology)
        metrics = {
            "normal_consistency": float(smoothness.detach()),
            "faces": float(len(surface.faces)),
        }
        return Rendered(out.images, cfg.normal_consistency_weight * smoothness, metrics)

    return sds_loop.optimize(
        run, prior, render, progress, stop=stop, on_save=on_save, save_every=save_every,
        pixel_prior=pixel_prior,
    )  # fmt: skip

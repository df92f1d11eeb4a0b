"""The fine stage: a DMTet mesh and its volume texture optimized by score distillation from a
latent prior (Magic3D §4.2).

Each iteration extracts the mesh with differentiable marching tetrahedra, draws `batch` close-up
cameras and point lights, rasterizes the mesh at high resolution with the texture queried at
each pixel's 3D point over the coarse environment map (kept, not optimized; a
`random_background` share of the views over random solid colours instead), scores the views
with SDS from a latent prior (gradients through its encoder; a pixel prior given beside it adds
its SDS on the views resized to its size), adds the normal-consistency
regularizer, and takes one Adam step on the SDF, the deformation and the texture, in the loop
that the SDS stages share (m3d.stages.sds_loop). Every random draw of iteration k comes from
a generator seeded by (seed, k), so a resumed run continues exactly where an uninterrupted one
would be.

`resolve` turns what a caller gives into a checked request (a field input is extracted first;
prompt, negative prompt and seed default to the input's); `run` is the stage
(m3d.stages.runner): what `m3d refine` and `m3d batch` call.
"""

from collections.abc import Callable
from dataclasses import dataclass, fields

import torch

from m3d.errors import InputError, M3dError
from m3d.fields.dmtet_state import MeshModel, mesh_tensors, parameters
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import PriorRef
from m3d.geometry.mesh_ops import normal_consistency
from m3d.render.backdrop import Backdrop
from m3d.render.raster import edge_topology
from m3d.render.surface import render_surface
from m3d.stages import edit, runner, sds_loop
from m3d.stages import extract as extraction
from m3d.stages import request as inputs
from m3d.stages.config import EditConfig, RefineConfig
from m3d.stages.guidance import guided
from m3d.stages.progress import Progress
from m3d.stages.request import Given, Request
from m3d.stages.runner import Saving
from m3d.stages.sds_loop import Rendered, SDSRun
from m3d.stages.surfaces import dmtet_model

FIELD_SETTINGS = {f.name for f in fields(EditConfig)}
"""What `--as field` takes: the edit stage's settings."""


def resolve(given: Given, as_field: bool = False) -> Request:
    """The refine `given` asks for: the mesh of a dmtet checkpoint, or of a field checkpoint
    extracted first (the preset's extract settings, with --grid and --threshold), optimized
    towards its prompt (or `given.prompt`; negative prompt and seed default to the input's)
    with a latent prior and the pixel prior that comes with it; or the refine saved in
    `given.resume`, continued with its own settings. `as_field`: the paper's fine NeRF, the
    edit of a field with its own prompt (m3d.stages.edit), which takes the edit stage's
    settings only."""
    given, grid = inputs.extract_options(given)
    if as_field:
        mesh = [k for k, v in given.options.items() if v is not None and k not in FIELD_SETTINGS]
        if mesh:
            option = "--" + mesh[0].replace("_", "-")
            raise InputError(f"{option}: a mesh refine's setting; --as field fine-tunes a field")
        if grid:
            raise InputError(
                "--grid and --threshold extract a mesh: leave them out with --as field"
            )
        return edit.resolve(given, edit.FINE_FIELD)
    at = inputs.opened(given, "refine", ("field", "dmtet"), ("dmtet",))
    not_resumed = {"seed": given.seed, "negative_prompt": given.negative_prompt, **grid}
    cfg = inputs.configured("refine", RefineConfig, given, at, **not_resumed)
    prior = inputs.stage_prior(given, at, "latent")
    inputs.check_space(prior, "latent", "refine")  # before its pixel prior's
    extract = None
    if at.resume is not None:
        prompt, negative, seed = inputs.resumed_prompt(given, at, "--prompt")
    else:
        manifest = at.input.manifest
        if manifest.kind == "field":
            extract = inputs.extract_config(given, grid)
        elif grid:
            raise InputError(
                f"{at.source}: is already a dmtet checkpoint; --grid and --threshold apply to "
                "a field checkpoint"
            )
        negative, seed = inputs.inherited(given, manifest)
        prompt = given.prompt or manifest.prompt
        prompt = inputs.checked_prompt(prompt, prior, negative, inputs.no_prompt(at))
    pixel = inputs.pixel_prior(given, prior, cfg, at)
    cfg = inputs.with_pixel_prior(cfg, prior, pixel, at, prompt, negative)
    cfg, guide = guided(given, cfg, prior, at.source, resumed=at.resume is not None)
    return Request(
        cfg,
        prior,
        prompt,
        negative,
        seed,
        pixel_prior=pixel,
        input=at.input,
        extract=extract,
        resume=at.resume,
        source=at.source,
        device=given.device,
        guide=guide,
    )


def run(
    request: Request, *, progress: Progress | None = None, saving: Saving | None = None
) -> Checkpoint:
    """The refined `dmtet` checkpoint (m3d.stages.runner; `resolve` makes the request); a
    request of `--as field` (an edit config) is the edit stage's run. The guidance is the
    config's, else the prior's own; the request's pixel prior scores the views too, at the
    config's `pixel_weight`."""
    if isinstance(request.cfg, EditConfig):
        return edit.run(request, progress=progress, saving=saving)
    return runner.run(STAGE, request, progress, saving)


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
    """A new refine run on the mesh of a `dmtet` checkpoint (extracted, or refined before);
    prompt and negative prompt default to the checkpoint's."""
    manifest = checkpoint.manifest
    model = dmtet_model(checkpoint, source).to(device)
    negative = manifest.negative_prompt if negative_prompt is None else negative_prompt
    return RefineRun(
        prompt=prompt or manifest.prompt,
        negative_prompt=negative,
        cfg=cfg,
        seed=seed,
        prior_ref=prior_ref,
        model=model,
        optimizer=_optimizer(cfg, model),
        earlier=manifest.lineage,
    )


def _start(request: Request) -> RefineRun:
    """A new refine run on the mesh of its input (a field input extracted first)."""
    checkpoint, source = request.input, request.source
    if checkpoint.manifest.kind == "field":
        checkpoint = extraction.run(checkpoint, request.extract, source=source)
    seed, ref, device = request.seed, request.prior.ref, request.device
    prompt, negative = request.prompt, request.negative_prompt
    return start_run(checkpoint, source, request.cfg, seed, ref, device, prompt, negative)


def _restore(cfg: RefineConfig, checkpoint: Checkpoint, source: str, device: str) -> RefineRun:
    model = dmtet_model(checkpoint, source).to(device)
    fields = runner.resumed_fields(checkpoint.manifest)
    return RefineRun(cfg=cfg, model=model, optimizer=_optimizer(cfg, model), **fields)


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
        run,
        prior,
        render,
        progress,
        stop=stop,
        on_save=on_save,
        save_every=save_every,
        pixel_prior=pixel_prior,
    )


def _optimize(run: RefineRun, request: Request, progress, on_save, save_every) -> RefineRun:
    pixel = request.pixel_prior.model if request.pixel_prior is not None else None
    model = request.prior.model
    return optimize(run, model, progress, on_save=on_save, save_every=save_every, pixel_prior=pixel)


STAGE = runner.Stage("refine", RefineConfig, _start, _restore, _optimize)

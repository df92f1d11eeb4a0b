"""The edit stage: a coarse field fine-tuned towards a new prompt (Magic3D §6, "prompt-based
editing through fine-tuning"; also the paper's "fine NeRF", `m3d refine --as field`).

The field's modules are loaded from the checkpoint with the config of its `coarse` record (hash
grid, occupancy grid, samples per ray and bound stay the input's), a fresh Adam optimizer is made,
and each iteration of the loop that the stages share (m3d.stages.sds_loop) renders the field as
the coarse stage renders it (m3d.stages.coarse.field_render) at the edit config's resolution,
scores the views with SDS from the prior (a latent one by default: the views are resized to its
image size and its encoder is differentiated; a pixel prior given beside a latent one adds its
SDS) with the new prompt, adds the opacity regularizer
and takes one step. There is no albedo-only warm-up: the field is already trained. Every random
draw of iteration k comes from a generator seeded by (seed, k), so a resumed edit continues
exactly where an uninterrupted one would be.

The structure term (m3d.stages.structure, `structure_weight`) holds the edited field's
occupancy to its input's, so that its surface moves only where the new prompt pulls harder; the
volume is checked for a collapse at the input's `collapse_checks` and at the end, and an edit
that collapses is a failure (m3d.stages.collapse; it does not start again).

With `keep_geometry` the density is kept exactly: the field's density and albedo come from one
MLP head over one hash encoding, so only the albedo rows of that head's output layer are
optimized (the gradient of its density row is zeroed, the encoding, the hidden layer and the
normal MLP are frozen, the occupancy grid is not updated), with the background.

The result is a `field` checkpoint whose prompt is the new one and whose lineage is the input's
plus an `edit` record; that record's config keeps the prompt it was edited from (`base_prompt`).
extract, refine and export read the field's architecture from the lineage's `coarse` record, so
they take an edited field as they take a coarse one.
"""

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from m3d.errors import CheckpointError, InputError
from m3d.fields.state import load_field, parameters
from m3d.formats.checkpoint import Checkpoint
from m3d.geometry.isosurface import auto_threshold
from m3d.stages import request as inputs
from m3d.stages import runner
from m3d.stages.coarse import CoarseRun, FieldRender, optimize_field
from m3d.stages.collapse import check_points, collapse, ended_collapsed
from m3d.stages.config import CoarseConfig, EditConfig, scored_as_its_prior
from m3d.stages.guidance import guided
from m3d.stages.lineage import stage_config
from m3d.stages.progress import Progress
from m3d.stages.request import Given, Request
from m3d.stages.runner import Saving
from m3d.stages.structure import Anchor, default_weight

APPEARANCE = ("geometry.density_albedo.out.weight", "geometry.density_albedo.out.bias")
ANCHOR = "edit.anchor"
"""The tensor of a resumable edit's anchor (m3d.stages.structure)."""
FINE_FIELD = "refine --as field"
"""The command of the paper's "fine NeRF": the edit of a field with its own prompt."""


def resolve(given: Given, command: str = "edit") -> Request:
    """The edit `given` asks for: a field checkpoint fine-tuned towards `given.prompt` (the
    negative prompt and seed default to the input's; the prior it names, else the builtin
    latent prior, with the pixel prior that comes with it), or the edit saved in
    `given.resume`, continued with its own settings. `command` FINE_FIELD is the fine NeRF:
    the prompt defaults to the input's."""
    at = inputs.opened(given, command, ("field", "dmtet"), ("field",))
    not_resumed = {"seed": given.seed, "negative_prompt": given.negative_prompt}
    cfg = inputs.configured("edit", EditConfig, given, at, **not_resumed)
    prior = inputs.stage_prior(given, at, "latent", either=True)
    if at.resume is not None:
        prompt, negative, seed = inputs.resumed_prompt(given, at, "--prompt")
    else:
        manifest = field_input(at.input, at.source, command).manifest
        negative, seed = inputs.inherited(given, manifest)
        prompt, missing = given.prompt, "give the new prompt: --prompt TEXT"
        if command == FINE_FIELD:  # the field's own prompt
            prompt, missing = prompt or manifest.prompt, inputs.no_prompt(at)
        prompt = inputs.checked_prompt(prompt, prior, negative, missing)
        cfg = replace(cfg, base_prompt=manifest.prompt or "")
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
        resume=at.resume,
        source=at.source,
        device=given.device,
        guide=guide,
    )


def run(
    request: Request, *, progress: Progress | None = None, saving: Saving | None = None
) -> Checkpoint:
    """The `field` checkpoint of an edit (m3d.stages.runner; `resolve` makes the request). The
    guidance is the config's, else the prior's own; a latent prior is joined by the request's
    pixel prior at the config's `pixel_weight`."""
    return runner.run(STAGE, request, progress, saving)


HINTS = {"edit": "edit the field, then refine", FINE_FIELD: "leave out --as field to refine a mesh"}


def field_input(checkpoint: Checkpoint, source: str, command: str = "edit") -> Checkpoint:
    """`checkpoint` if it is a field checkpoint; anything else is refused with what to do."""
    kind = checkpoint.manifest.kind
    if kind != "field":
        raise InputError(
            f"{source}: is a {kind} checkpoint; {command} works on a field checkpoint; "
            f"{HINTS[command]}"
        )
    return checkpoint


@dataclass(kw_only=True)
class EditRun(CoarseRun):
    """An edit of a field: its modules, the coarse config they were built with, the optimizer."""

    stage = "edit"
    volume: CoarseConfig  # the input's coarse config: architecture and volume rendering
    anchor: Anchor | None = None  # the input's occupancy, for the structure term

    def checkpoint(self, with_optimizer: bool = True) -> Checkpoint:
        made = super().checkpoint(with_optimizer)
        if with_optimizer and self.anchor is not None:  # a resumed edit holds to its input
            made.tensors[ANCHOR] = self.anchor.grid
        return made

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        named = parameters(self.geometry, self.background)
        if self.cfg.keep_geometry:
            kept = (k for k in named if k in APPEARANCE or k.startswith("background."))
            named = {k: named[k] for k in kept}
        return named


def start_run(
    checkpoint: Checkpoint,
    source: str,
    cfg: EditConfig,
    seed: int,
    prior_ref,
    device: str = "cpu",
    prompt: str = "",
    negative_prompt: str = "",
) -> "EditRun":
    """A new edit of a field checkpoint (its modules loaded, a fresh optimizer)."""
    fields = {"prompt": prompt, "negative_prompt": negative_prompt, "seed": seed}
    fields |= {"prior_ref": prior_ref, "earlier": checkpoint.manifest.lineage}
    return _edit_run(checkpoint, source, device, cfg, **fields)


def _start(request: Request) -> "EditRun":
    fields = runner.new_fields(request, request.input.manifest.lineage)
    return _edit_run(request.input, request.source, request.device, request.cfg, **fields)


def _restore(cfg: EditConfig, checkpoint: Checkpoint, source: str, device: str) -> "EditRun":
    fields = runner.resumed_fields(checkpoint.manifest)
    return _edit_run(checkpoint, source, device, cfg, resumed=True, **fields)


def _edit_run(
    checkpoint: Checkpoint, source: str, device: str, cfg: EditConfig, resumed=False, **run
) -> EditRun:
    volume = stage_config(checkpoint.manifest, "coarse", CoarseConfig, source)
    cfg = default_weight(cfg, cfg.base_prompt or checkpoint.manifest.prompt or "", run["prompt"])
    geometry, background, occupancy = load_field(volume, checkpoint.tensors, source)
    geometry.to(device), background.to(device)
    anchor = None
    if cfg.structure_weight and not cfg.keep_geometry:
        if resumed:  # it holds to the anchor it saved
            anchor = _saved_anchor(checkpoint, volume, source)
        else:  # a new edit holds to its input's occupancy
            anchor = Anchor.of(geometry, volume)
    optimizer = _optimizer(cfg, geometry, background)
    return EditRun(
        cfg=cfg,
        volume=volume,
        geometry=geometry,
        background=background,
        occupancy=occupancy,
        optimizer=optimizer,
        anchor=anchor,
        **run,
    )


def _saved_anchor(checkpoint: Checkpoint, volume: CoarseConfig, source: str) -> Anchor:
    """The anchor a resumable edit saved."""
    grid = checkpoint.tensors.get(ANCHOR)
    if grid is None:
        raise CheckpointError(
            f"{source}: a resumable edit with a structure term but no '{ANCHOR}' tensor; "
            "was it written by m3d?"
        )
    level = auto_threshold(volume.samples_per_ray)
    return Anchor.from_grid(grid.float(), volume.bound_radius, level)


def _optimizer(cfg: EditConfig, geometry, background) -> torch.optim.Optimizer:
    if cfg.keep_geometry:
        geometry.requires_grad_(False)
        out = geometry.density_albedo.out
        out.requires_grad_(True)
        for p in (out.weight, out.bias):  # row 0 is the density's: its gradient is always zero
            p.register_hook(_without_density_row)
        appearance = [out.weight, out.bias]
    else:
        appearance = list(geometry.parameters())
    return torch.optim.Adam(
        [
            {"params": appearance, "lr": cfg.lr},
            {"params": list(background.parameters()), "lr": cfg.lr * cfg.background_lr_scale},
        ],
        eps=1e-15,
    )


def _without_density_row(grad: torch.Tensor) -> torch.Tensor:
    return grad.index_fill(0, torch.zeros(1, dtype=torch.long, device=grad.device), 0.0)


def optimize(
    run: EditRun,
    prior,
    progress: Progress | None = None,
    stop: int | None = None,
    on_save: Callable[[EditRun], None] | None = None,
    save_every: int = 0,
    pixel_prior=None,
) -> EditRun:
    """Iterate until `stop` (default cfg.iters); `on_save` every `save_every` iterations; with
    `keep_geometry` the occupancy grid stays as the input's (the density does not change). The
    SDS settings and framing the config leaves open are the prior's space's (and recorded);
    `pixel_prior` scores the views too at the config's `pixel_weight`."""
    run.cfg = cfg = scored_as_its_prior(run.cfg, prior.space)
    kept = cfg.keep_geometry
    how = FieldRender(
        run.volume,
        cfg.resolution,
        cfg.opacity_weight,
        0.0,
        not kept,
        run.anchor,
        cfg.structure_weight,
    )
    return optimize_field(
        run,
        prior,
        progress,
        how,
        stop=stop,
        on_save=on_save,
        save_every=save_every,
        pixel_prior=pixel_prior,
    )


def optimize_guarded(
    run: EditRun,
    prior,
    progress: Progress | None = None,
    *,
    on_save: Callable[[EditRun], None] | None = None,
    save_every: int = 0,
    pixel_prior=None,
) -> EditRun:
    """`optimize` to the end, checking the field's volume at its coarse record's
    `collapse_checks` and at the end (m3d.stages.collapse): an edit that empties the field or
    fills its bound ends there as a failure (`keep_collapsed`: it runs to the end and is kept,
    recorded as collapsed). An edit does not start again: its field is its input's."""
    cfg, volume = run.cfg, run.volume
    for at in check_points(volume.collapse_checks, cfg.iters, run.iteration):
        optimize(run, prior, progress, at, on_save, save_every, pixel_prior)
        found = None if cfg.keep_geometry else collapse(run.geometry, volume)
        if found is not None and (at == cfg.iters or not cfg.keep_collapsed):
            return ended_collapsed(run, found)
    return run


def _optimize(run: EditRun, request: Request, progress, on_save, save_every) -> EditRun:
    pixel = request.pixel_prior.model if request.pixel_prior is not None else None
    model = request.prior.model
    return optimize_guarded(
        run, model, progress, on_save=on_save, save_every=save_every, pixel_prior=pixel
    )


STAGE = runner.Stage("edit", EditConfig, _start, _restore, _optimize)

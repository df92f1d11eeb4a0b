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

from m3d.errors import InputError
from m3d.fields.state import load_field, parameters
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import PriorRef
from m3d.formats.optim import unpack_optimizer
from m3d.stages import sds_loop
from m3d.stages.coarse import CoarseRun, optimize_field
from m3d.stages.config import CoarseConfig, EditConfig, check, scored_as_its_prior
from m3d.stages.mesh_state import stage_config
from m3d.stages.progress import Progress

APPEARANCE = ("geometry.density_albedo.out.weight", "geometry.density_albedo.out.bias")


def run(
    checkpoint: Checkpoint | None,
    cfg: EditConfig | None,
    prior,
    *,
    prompt: str | None,
    negative_prompt: str | None = None,
    keep_geometry: bool = False,
    progress: Progress | None = None,
    resume: Checkpoint | None = None,
    on_save: Callable[[Checkpoint], None] | None = None,
    save_every: int = 0,
    seed: int | None = None,
    prior_ref: PriorRef | None = None,
    prior_name: str | None = None,
    pixel_prior=None,
    pixel_prior_name: str = "",
    device: str = "cpu",
    source: str = "<stdin>",
) -> Checkpoint:
    """The `field` checkpoint of `checkpoint` (a field checkpoint) fine-tuned towards `prompt`,
    or of the edit saved in `resume` (continued; `cfg`, if given, may only extend its `iters`).
    The negative prompt and the seed default to the input's; the guidance is `cfg`'s, else the
    prior's own; `keep_geometry` (or cfg.keep_geometry) keeps the density exactly. Any prior
    works (`prior_name` is not needed); a latent one is joined by `pixel_prior` (if given) at
    the config's `pixel_weight`. `on_save` as in m3d.stages.coarse.run."""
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
        manifest = field_input(checkpoint, source).manifest
        negative = manifest.negative_prompt if negative_prompt is None else negative_prompt
        missing = "give the new prompt: --prompt TEXT"
        prompt = sds_loop.check_prompt(prompt, prior, negative, missing)
        cfg = cfg or EditConfig()
        keep = keep_geometry or cfg.keep_geometry
        cfg = check(replace(cfg, keep_geometry=keep, base_prompt=manifest.prompt or ""))
        cfg = sds_loop.with_pixel_prior(cfg, prior, pixel_prior, prompt, negative, pixel_prior_name)
        seed = (manifest.seed or 0) if seed is None else seed
        state = start_run(checkpoint, source, cfg, seed, prior_ref, device, prompt, negative)
    save = None if on_save is None else lambda r: on_save(r.checkpoint(with_optimizer=True))
    optimize(state, prior, progress, on_save=save, save_every=save_every, pixel_prior=pixel_prior)
    return state.checkpoint(with_optimizer=bool(save_every))


def refine_field(
    checkpoint: Checkpoint | None,
    cfg: EditConfig | None,
    prior,
    *,
    extract=None,
    prompt: str | None = None,
    **options,
) -> Checkpoint:
    """`m3d refine --as field`: the paper's "fine NeRF", the edit of a field checkpoint with its
    own prompt (or `prompt`), written as a field checkpoint with an `edit` record. `extract`
    settings are refused (they belong to a mesh); the other options are `run`'s."""
    source = options.get("source", "<stdin>")
    if extract is not None:
        raise InputError("--grid and --threshold extract a mesh: leave them out with --as field")
    if options.get("resume") is None:
        hint = "leave out --as field to refine a mesh"
        manifest = field_input(checkpoint, source, "refine --as field", hint).manifest
        prompt = prompt or manifest.prompt
        if not prompt:
            raise InputError(f"{source}: the checkpoint has no prompt; pass --prompt")
    return run(checkpoint, cfg, prior, prompt=prompt, **options)


def field_input(
    checkpoint: Checkpoint | None,
    source: str,
    command: str = "edit",
    hint: str = "edit the field, then refine",
) -> Checkpoint:
    """`checkpoint` if it is a field checkpoint; anything else is refused with what to do."""
    if checkpoint is None:
        raise InputError(f"{command} needs a field checkpoint: give INPUT, or --resume CKPT")
    kind = checkpoint.manifest.kind
    if kind != "field":
        raise InputError(
            f"{source}: is a {kind} checkpoint; {command} works on a field checkpoint; {hint}"
        )
    return checkpoint


@dataclass(kw_only=True)
class EditRun(CoarseRun):
    """An edit of a field: its modules, the coarse config they were built with, the optimizer."""

    stage = "edit"
    volume: CoarseConfig  # the input's coarse config: architecture and volume rendering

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
    prior_ref: PriorRef | None,
    device: str,
    prompt: str,
    negative_prompt: str,
) -> EditRun:
    """A new edit of a field checkpoint (its modules loaded, a fresh optimizer)."""
    manifest = checkpoint.manifest
    return _edit_run(
        checkpoint,
        source,
        device,
        cfg,
        prompt=prompt,
        negative_prompt=negative_prompt,
        seed=seed,
        prior_ref=prior_ref,
        earlier=manifest.lineage,
    )


def recorded_config(checkpoint: Checkpoint, source: str) -> EditConfig:
    """The config of the edit a resumable field checkpoint was saved from."""
    return sds_loop.recorded_config(checkpoint, source, "edit", EditConfig)


def resume_run(
    checkpoint: Checkpoint, source: str, device: str = "cpu", cfg: EditConfig | None = None
) -> EditRun:
    """The edit a resumable field checkpoint was saved from (`cfg` may extend its iters)."""
    manifest = checkpoint.manifest
    cfg = sds_loop.resumed_config(recorded_config(checkpoint, source), cfg, source)
    state = _edit_run(checkpoint, source, device, cfg, **sds_loop.resumed_fields(manifest))
    params = state.parameters()
    unpack_optimizer(state.optimizer, params, manifest.optimizer, checkpoint.tensors, source)
    return state


def _edit_run(checkpoint: Checkpoint, source: str, device: str, cfg: EditConfig, **run) -> EditRun:
    volume = stage_config(checkpoint.manifest, "coarse", CoarseConfig, source)
    geometry, background, occupancy = load_field(volume, checkpoint.tensors, source)
    geometry.to(device), background.to(device)
    optimizer = _optimizer(cfg, geometry, background)
    return EditRun(
        cfg=cfg,
        volume=volume,
        geometry=geometry,
        background=background,
        occupancy=occupancy,
        optimizer=optimizer,
        **run,
    )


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
    return optimize_field(
        run, prior, progress, volume=run.volume, resolution=cfg.resolution,
        opacity_weight=cfg.opacity_weight, update_occupancy_grid=not cfg.keep_geometry,
        stop=stop, on_save=on_save, save_every=save_every, pixel_prior=pixel_prior,
    )  # fmt: skip

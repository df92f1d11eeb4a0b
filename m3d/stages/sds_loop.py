"""The optimisation that coarse and refine share: seeded draws, render, SDS, step, save, resume.

Iteration k, with the generator of (seed, k) (m3d.stages.loop):
1. the stage's `prepare` (the coarse stage updates its occupancy grid here);
2. `batch` cameras and point lights from the config's distributions;
3. each view's shading: albedo-only for the first `warmup` iterations, then textureless with
   probability `textureless_prob`, else soft-lit with a random amount of shading;
4. the stage's `render`: the views, its regularizer loss and its metrics;
5. SDS on the views with DreamFusion's view-dependent prompts and the views' cameras (which a
   camera-aware prior reads and the others ignore); a latent-prior stage given a
   pixel prior adds that prior's SDS, `pixel_weight` times, on the views resized to its size,
   with the coarse stage's timesteps and weighting, at `pixel_guidance_scale`;
6. one optimizer step on SDS plus the regularizer.
A run is saved as a checkpoint of its stage's kind, with the optimizer's state when it is to be
resumed; `SDSRun.checkpoint` writes what every stage shares (prompt, prior, seed, lineage).
"""

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from m3d.errors import InputError, M3dError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, PriorRef, StageRecord
from m3d.formats.optim import pack_optimizer
from m3d.priors.ism import interval_score
from m3d.priors.protocol import Prior, view_prompts
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from m3d.render.cameras import Cameras, sample_cameras
from m3d.stages.config import config_to_dict
from m3d.stages.loop import iterate
from m3d.stages.progress import Progress


@dataclass(frozen=True)
class Rendered:
    """What a stage's render gives the loop: (B, H, W, 3) views, a regularizer, metrics."""

    images: Tensor
    regularizer: Tensor
    metrics: Mapping[str, float]


Render = Callable[[Cameras, tuple[str, ...], Tensor, torch.Generator], Rendered]


@dataclass(kw_only=True)
class SDSRun(ABC):
    """What every resumable SDS run holds; a stage adds its modules, `tensors` and
    `parameters` (the optimized tensors under their checkpoint names)."""

    stage: ClassVar[str]
    kind: ClassVar[str]
    prompt: str
    negative_prompt: str
    cfg: Any
    seed: int
    prior_ref: PriorRef | None
    optimizer: torch.optim.Optimizer
    earlier: tuple[StageRecord, ...] = ()  # the lineage of the input
    iteration: int = 0
    seconds: float = 0.0

    @abstractmethod
    def tensors(self) -> dict[str, Tensor]:
        """The checkpoint's tensors (without the optimizer's)."""

    @abstractmethod
    def parameters(self) -> dict[str, torch.nn.Parameter]:
        """The optimized tensors, under their checkpoint names."""

    def checkpoint(self, with_optimizer: bool = True) -> Checkpoint:
        tensors, record = self.tensors(), None
        if with_optimizer:
            record, optim_tensors = pack_optimizer(self.optimizer, self.parameters())
            tensors |= optim_tensors
        stage = StageRecord(self.stage, config_to_dict(self.cfg), self.iteration, self.seconds)
        manifest = Manifest(
            kind=self.kind,
            prompt=self.prompt,
            negative_prompt=self.negative_prompt,
            prior=self.prior_ref,
            seed=self.seed,
            lineage=(*self.earlier, stage),
            optimizer=record,
        )
        return Checkpoint(manifest, tensors)


SCORES = {"sds": sds, "ism": interval_score}
"""The score distillation of each `score` a stage config may name."""


def sds_config(cfg) -> SDSConfig:
    """Score distillation as a stage config sets it (its guidance already resolved); a stage
    with a `score` field may choose interval score matching."""
    ism = {k: getattr(cfg, k) for k in ("score", "interval", "inversion_steps") if hasattr(cfg, k)}
    if ism.get("score", "sds") not in SCORES:
        raise ValueError(f"unknown score {ism['score']!r}: choose one of {', '.join(SCORES)}")
    return SDSConfig(cfg.guidance_scale, TimestepRange(tuple(cfg.t_range)), cfg.weighting, **ism)


def optimize(
    run: SDSRun,
    prior: Prior,
    render: Render,
    progress: Progress | None = None,
    *,
    prepare: Callable[[int, torch.Generator], None] | None = None,
    warmup: float = 0.0,
    stop: int | None = None,
    on_save: Callable[[SDSRun], None] | None = None,
    save_every: int = 0,
    pixel_prior: Prior | None = None,
) -> SDSRun:
    """Iterate `run` until `stop` (default its cfg.iters); see the module's steps. A config
    without a guidance scale takes the prior's own, which the run then records; `pixel_prior`
    scores the views too when the config has a `pixel_weight` above 0."""
    from dataclasses import replace

    run.cfg = with_guidance(run.cfg, prior)
    guidance = sds_config(run.cfg)
    weight, pixel = getattr(run.cfg, "pixel_weight", 0.0) or 0.0, None
    if pixel_prior is not None and weight and prior.space == "latent":
        run.cfg = with_guidance(run.cfg, pixel_prior, BESIDE, "pixel_guidance_scale")
        pixel = (pixel_prior, pixel_scoring(pixel_prior, run.cfg.pixel_guidance_scale), weight)
    elif hasattr(run.cfg, "pixel_weight"):  # recorded as run: no pixel prior
        run.cfg = replace(run.cfg, pixel_weight=0.0, pixel_guidance_scale=None, pixel_prior="")

    def step(k: int, generator: torch.Generator) -> dict[str, float]:
        if prepare is not None:
            prepare(k, generator)
        return _step(run, prior, render, guidance, generator, warmup, pixel)

    return iterate(
        run, run.cfg.iters, step, progress, stop=stop, on_save=on_save, save_every=save_every
    )


BESIDE = "beside_guidance_scale"
"""The attribute of a pixel prior's guidance where it scores beside a latent prior."""


def pixel_scoring(prior: Prior, guidance: float | None = None) -> SDSConfig:
    """How a pixel prior scores a latent-prior stage's views: with the coarse stage's timesteps
    and weighting, at `guidance` (None: the prior's own beside a latent prior)."""
    from m3d.stages.config import CoarseConfig

    return sds_config(with_guidance(CoarseConfig(guidance_scale=guidance), prior, BESIDE))


def _step(run: SDSRun, prior, render: Render, guidance, generator, warmup: float, pixel=None):
    cfg = run.cfg
    cameras = sample_cameras(cfg.batch, cfg, generator)
    if run.iteration < warmup:
        modes, mix = ("albedo",) * cfg.batch, torch.zeros(cfg.batch)
    else:
        mix = torch.rand(cfg.batch, generator=generator)  # the soft mode's amount of shading
        textureless = torch.rand(cfg.batch, generator=generator) < cfg.textureless_prob
        modes = tuple("textureless" if t else "soft" for t in textureless.tolist())
    out = render(cameras, modes, mix, generator)
    prompts = view_prompts(run.prompt, cameras.view_labels())
    negative = [run.negative_prompt] * cfg.batch
    images = out.images.permute(0, 3, 1, 2)
    views = cameras.conditioning()  # what a camera-aware prior reads beside the view words
    score = SCORES[guidance.score]
    scored = score(prior, images, prompts, guidance, generator, negative, run.iteration, views)
    loss, finite, metrics = scored.loss + out.regularizer, scored.finite, {}
    if pixel is not None:
        pixel_prior, scoring, weight = pixel
        extra = sds(
            pixel_prior, images, prompts, scoring, generator, negative, run.iteration, views
        )
        loss, finite = loss + weight * extra.loss, finite and extra.finite
        metrics["pixel_sds_grad2"] = float(extra.gradient.square().mean())
    if not finite or not bool(torch.isfinite(loss.detach())):
        raise _diverged(run, "the SDS gradient" if not finite else "the loss")
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grads = [p.grad for group in run.optimizer.param_groups for p in group["params"]]
    if not all(bool(torch.isfinite(g).all()) for g in grads if g is not None):
        raise _diverged(run, "the gradient")
    run.optimizer.step()
    return {"sds_grad2": float(scored.gradient.square().mean()), **metrics, **out.metrics}


def _diverged(run: SDSRun, what: str) -> M3dError:
    """The error that stops a run whose step went NaN or infinite, before the step is taken: the
    run is not saved in that state."""
    return M3dError(
        f"{run.stage}: {what} is not finite at iteration {run.iteration + 1}; lower "
        "--guidance-scale or the learning rate, or resume from an earlier save"
    )


def check_prior(prior: Prior, space: str, stage: str, named: str | None) -> None:
    """A stage's prior must work in its space."""
    if prior.space != space:
        other = "latent" if space == "pixel" else "pixel"
        raise InputError(
            f"--prior {named or 'builtin'}: {stage} needs a {space} prior, not a {other} one"
        )


def check_prompt(prompt: str | None, prior: Prior, negative: str, missing: str) -> str:
    """A prompt the prior can encode (unknown words fail now, not after the first step);
    `missing` is the message for no prompt, or one of blanks only."""
    if not prompt or not prompt.strip():
        raise InputError(missing)
    prior.encode_prompts([prompt], [negative])
    return prompt


def with_pixel_prior(cfg, prior: Prior, pixel_prior: Prior | None, prompt: str, negative: str,
                     name: str = "", resumed: str | None = None):  # fmt: skip
    """`cfg` as a stage of `prior` runs it beside `pixel_prior` (or None; `name`, as
    --pixel-prior names it, is recorded), which must encode the prompt. A run resumed from
    `resumed` needs the pixel prior it had; without one `optimize` records none."""
    from dataclasses import replace

    if pixel_prior is not None and prior.space == "latent":
        if pixel_prior.space != "pixel":
            named = f"--pixel-prior {name}" if name else "--pixel-prior"
            raise InputError(f"{named}: a latent prior; give a pixel prior")
        pixel_prior.encode_prompts([prompt], [negative])
        return cfg if resumed is not None else replace(cfg, pixel_prior=name)
    weight = cfg.pixel_weight or 0.0
    if resumed is not None and weight > 0:
        raise InputError(
            f"--resume {resumed}: the run was scored beside the pixel prior "
            f"{cfg.pixel_prior or '(unnamed)'} (pixel_weight {weight:g}); pass --pixel-prior "
            "PRIOR, the one it was made with"
        )
    return cfg


def check_resumed_prompt(run: SDSRun, prompt: str | None, source: str, option: str) -> None:
    """A prompt given with --resume must be the run's own."""
    from m3d.errors import quoted

    if prompt and prompt != run.prompt:
        raise InputError(
            f"--resume {source}: the run is for {quoted(run.prompt)}, not {quoted(prompt)}; "
            f"leave {option} out to continue it"
        )


def with_guidance(cfg, prior: Prior, own: str = "guidance_scale", field: str = "guidance_scale"):
    """`cfg` with its guidance `field` resolved: its own if set, else the prior's (recorded as
    used): its attribute `own` where it has one (the coarse stage asks for
    `coarse_guidance_scale`), else its `guidance_scale`."""
    from dataclasses import replace

    if getattr(cfg, field) is not None:
        return cfg
    scale = getattr(prior, own, None)
    return replace(cfg, **{field: float(prior.guidance_scale if scale is None else scale)})


def recorded_config(checkpoint: Checkpoint, source: str, stage: str, cls: type):
    """The `cls` config of the `stage` run a resumable checkpoint was saved from."""
    from m3d.formats.configs import config_from_dict

    manifest = checkpoint.manifest
    last = manifest.lineage[-1] if manifest.lineage else None
    if manifest.optimizer is None or last is None or last.stage != stage:
        raise InputError(f"{source}: not a resumable {stage} run (written without optimizer state)")
    return config_from_dict(cls, last.config, source)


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


def resumed_config(recorded, cfg, source: str):
    """The config a resumed run continues with: the recorded one, whose `iters` `cfg` may
    extend; any other difference is refused, not applied."""
    from dataclasses import fields, replace

    if cfg is None:
        return recorded
    for f in fields(recorded):
        if f.name == "iters":
            continue
        mine, theirs = getattr(cfg, f.name), getattr(recorded, f.name)
        if mine is not None and mine != theirs:
            raise InputError(
                f"--resume {source}: the run was made with {f.name} {theirs!r}, not {mine!r}; "
                "a resumed run keeps its settings (only --iters may change)"
            )
    return replace(recorded, iters=cfg.iters)

"""The optimisation every SDS stage shares (coarse, edit, refine): seeded draws, render, SDS, step.

Iteration k, with the generator of (seed, k) (m3d.stages.loop):
1. the stage's `prepare` (the coarse stage updates its occupancy grid here);
2. `batch` cameras and point lights from the config's distributions;
3. each view's shading: albedo-only for the first `warmup` iterations, then textureless with
   probability `textureless_prob`, else soft-lit with a random amount of shading;
4. the stage's `render`: the views, its regularizer loss and its metrics;
5. SDS on the views with DreamFusion's view-dependent prompts and the views' cameras (which a
   camera-aware prior reads and the others ignore), and, for a run guided by reference images
   (`SDSRun.references`), each view's reference under the paper's extended guidance at the
   config's `style_weights` (scaled to the run's guidance) below `style_below`; a latent-prior
   stage given a pixel prior adds that prior's SDS, `pixel_weight` times, on the views resized
   to its size, with the coarse stage's timesteps and weighting, at `pixel_guidance_scale`
   (with the references too where that prior reads images);
6. one optimizer step on SDS plus the regularizer.
A run is saved as a checkpoint of its stage's kind, with the optimizer's state when it is to be
resumed; `SDSRun.checkpoint` writes what every stage shares (prompt, prior, seed, lineage).
"""

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import torch
from torch import Tensor

from m3d.errors import M3dError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, PriorRef, StageRecord
from m3d.formats.optim import pack_optimizer
from m3d.priors import names
from m3d.priors.ism import interval_score
from m3d.priors.protocol import PixelPrior, Prior, view_prompts
from m3d.priors.references import scaled_weights
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from m3d.render.cameras import Cameras, sample_cameras
from m3d.stages.collapse import collapsed_record
from m3d.stages.config import CoarseConfig, config_to_dict
from m3d.stages.guidance import Encoded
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
    references: Encoded | None = None  # the run's reference images, encoded (not saved)
    collapsed: dict[str, Any] | None = None  # kept though collapsed (m3d.stages.collapse)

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
            lineage=(*self.earlier, stage, *collapsed_record(self)),
            optimizer=record,
        )
        return Checkpoint(manifest, tensors)


SCORES = dict(zip(names.SCORES, (sds, interval_score), strict=True))
"""The score distillation of each `score` a stage config may name (m3d.priors.names)."""


def sds_config(cfg, guided: bool = False) -> SDSConfig:
    """Score distillation as a stage config sets it (its guidance already resolved); a stage
    with a `score` field may choose interval score matching. `guided`: with reference images,
    at the config's style weights in the units of its guidance, below its `style_below`."""
    ism = {k: getattr(cfg, k) for k in ("score", "interval", "inversion_steps") if hasattr(cfg, k)}
    if guided:
        weights = scaled_weights(tuple(cfg.style_weights), cfg.guidance_scale)
        ism |= {"style_weights": weights, "style_below": cfg.style_below}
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
    pixel_prior: PixelPrior | None = None,
    guidance: float | None = None,
) -> SDSRun:
    """Iterate `run` until `stop` (default its cfg.iters); see the module's steps. A config
    without a guidance scale takes `guidance` (None: the prior's `guidance_scale`), which the
    run then records; `pixel_prior` scores the views too when the config has a `pixel_weight`
    above 0, at its `pixel_guidance_scale` (None: the pixel prior's own beside a latent prior)."""
    own = prior.guidance_scale if guidance is None else guidance
    run.cfg = with_guidance(run.cfg, "guidance_scale", own)
    references = run.references
    scoring, pixel = sds_config(run.cfg, guided=references is not None), None
    weight = getattr(run.cfg, "pixel_weight", 0.0) or 0.0  # coarse has none
    if pixel_prior is not None and weight and prior.space == "latent":
        beside = pixel_prior.beside_guidance_scale
        run.cfg = with_guidance(run.cfg, "pixel_guidance_scale", beside)
        styled = run.cfg if references is not None and references.pixel is not None else None
        pixel = (pixel_prior, pixel_scoring(run.cfg.pixel_guidance_scale, styled), weight)
    elif hasattr(run.cfg, "pixel_weight"):  # recorded as run: no pixel prior
        run.cfg = replace(run.cfg, pixel_weight=0.0, pixel_guidance_scale=None, pixel_prior="")

    def step(k: int, generator: torch.Generator) -> dict[str, float]:
        if prepare is not None:
            prepare(k, generator)
        return _step(run, prior, render, scoring, generator, warmup, pixel)

    return iterate(
        run, run.cfg.iters, step, progress, stop=stop, on_save=on_save, save_every=save_every
    )


def with_guidance(cfg, field: str, guidance: float):
    """`cfg` with its guidance `field` resolved: its own if set, else `guidance`."""
    if getattr(cfg, field) is not None:
        return cfg
    return replace(cfg, **{field: float(guidance)})


def pixel_scoring(guidance: float, styled=None) -> SDSConfig:
    """How a pixel prior scores a latent-prior stage's views: with the coarse stage's timesteps
    and weighting, at `guidance`; guided by reference images at the style weights and threshold
    of the config `styled` (None: not guided)."""
    cfg = CoarseConfig(guidance_scale=guidance)
    if styled is not None:
        cfg = replace(cfg, style_weights=styled.style_weights, style_below=styled.style_below)
    return sds_config(cfg, guided=styled is not None)


def shading(cfg, generator: torch.Generator) -> tuple[tuple[str, ...], Tensor]:
    """A step's shading modes after warm-up, one per view of `cfg.batch`: textureless with
    probability `cfg.textureless_prob`, else soft-lit with a random amount of shading (`mix`)."""
    mix = torch.rand(cfg.batch, generator=generator)  # the soft mode's amount of shading
    textureless = torch.rand(cfg.batch, generator=generator) < cfg.textureless_prob
    return tuple("textureless" if t else "soft" for t in textureless.tolist()), mix


def _step(run: SDSRun, prior, render: Render, guidance, generator, warmup: float, pixel=None):
    cfg = run.cfg
    cameras = sample_cameras(cfg.batch, cfg, generator)
    if run.iteration < warmup:
        modes, mix = ("albedo",) * cfg.batch, torch.zeros(cfg.batch)
    else:
        modes, mix = shading(cfg, generator)
    out = render(cameras, modes, mix, generator)
    prompts = view_prompts(run.prompt, cameras.view_labels())
    negative = [run.negative_prompt] * cfg.batch
    images = out.images.permute(0, 3, 1, 2)
    views = cameras.conditioning()  # what a camera-aware prior reads beside the view words
    refs = run.references
    shown = None if refs is None else refs.prior.for_views(cameras)
    score = SCORES[guidance.score]
    scored = score(
        prior, images, prompts, guidance, generator, negative, run.iteration, views, shown
    )
    loss, finite, metrics = scored.loss + out.regularizer, scored.finite, {}
    if pixel is not None:
        pixel_prior, scoring, weight = pixel
        beside = None if refs is None or refs.pixel is None else refs.pixel.for_views(cameras)
        extra = sds(
            pixel_prior, images, prompts, scoring, generator, negative, run.iteration, views, beside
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

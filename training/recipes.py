"""The builtin priors' training recipes: what each trains, on which data, with which loss.

- `pixel`: the coarse stage's 32² prior, on world renders drawn afresh at every step;
- `vae`: the latent prior's autoencoder, on random crops of a pool of 128² renders;
- `latent`: the refine stage's prior, a denoiser of the (frozen) VAE's latents of a pool of 128²
  renders, with its own text encoder.

A recipe's `loss(generator)` draws every random number of a step from the generator the run's
loop gives it (seeded by (seed, step)), and pools are rendered from the seed alone, so a run
resumed from its checkpoint reaches exactly the weights of an uninterrupted run. training.run
trains them, training.begin starts a run, training.cli is the command line around these.
"""

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Annotated, Any, ClassVar

import torch
from torch import Tensor, nn

from m3d.errors import InputError
from m3d.formats.configs import Between, OneOf
from m3d.priors.builtin.model import (
    LATENT_RECIPE,
    PIXEL_RECIPE,
    VAE_RECIPE,
    BuiltinLatentPrior,
    BuiltinPixelPrior,
    LatentConfig,
)
from m3d.priors.builtin.reference import fit_loss
from m3d.priors.builtin.vae import VAE, VAEConfig, vae_loss
from m3d.priors.protocol import denoising_loss, noise_prediction_loss
from m3d.render.camera_distribution import COARSE_CAMERAS
from m3d.world.captions import parse
from m3d.world.render import SHADINGS
from training.pools import (
    MIXES,
    PRIOR_SHADINGS,
    Batch,
    Pool,
    rendered_pool,
    shape_caption,
    training_batch,
)


@dataclass(frozen=True)
class TrainConfig:
    """How the builtin pixel prior is trained."""

    steps: int = 12000
    """Optimizer steps."""
    scenes: int = 8
    """Scenes per batch."""
    views: int = 4
    """Views per scene."""
    lr: float = 3e-4
    """Adam learning rate."""
    ema: float = 0.999
    """Decay of the exponential moving average of the weights that the prior ships (0: none)."""
    seed: int = 0
    """Seed of the initial weights and of the data stream."""
    mix: Annotated[str, OneOf(MIXES)] = "captions"
    """How scenes are drawn (training.pools.MIXES): every caption or every object equally likely."""
    camera_drop: Annotated[float, Between(0.0, 1.0)] = 0.1
    """A camera-aware prior: share of views trained without their camera, so that it also
    predicts where no camera is given (as the empty prompt does for guidance)."""
    reference_drop: Annotated[float, Between(0.0, 1.0)] = 0.5
    """An image-conditioned prior: share of views trained without their reference image (the
    text is dropped independently), so that guidance has each of its terms."""
    branch_lr_scale: Annotated[float, Between(0.0, 1000.0)] = 1.0
    """The learning rate of a prior's added branches (camera, reference) as a multiple of `lr`
    (a fine-tune trains them from zero beside weights that are already trained)."""
    shape_only: Annotated[float, Between(0.0, 1.0)] = 0.5
    """An image-conditioned prior: share of the scenes given a style image that are captioned
    by their object alone, so that the image is what says their colour and pattern."""
    reference_fit: Annotated[float, Between(0.0, 1000.0)] = 1.0
    """An image-conditioned prior: weight of the reference tokens' fit to the text encoder's
    tokens of their scene's caption (m3d.priors.builtin.reference.fit_loss), beside the
    denoising loss."""
    reference_only: bool = False
    """An image-conditioned prior: train its reference encoder alone, the denoiser and text
    encoder frozen (what it predicts without an image stays what it was, bit for bit)."""

    # Keys recorded since later versions, and what a run recorded before them trained with.
    ADDED: ClassVar[tuple[dict[str, Any], ...]] = (
        {"camera_drop": 0.0},
        {"reference_drop": 0.0},
        {"branch_lr_scale": 1.0},
        {"shape_only": 0.0},
        {"reference_fit": None},
        {"reference_only": False},
    )


@dataclass(frozen=True)
class VAETrainConfig:
    """How the builtin latent prior's autoencoder is trained."""

    steps: int = 4000
    """Optimizer steps."""
    batch: int = 32
    """Crops per batch."""
    crop: int = 32
    """Side of the random crops (pixels) the autoencoder trains on."""
    scenes: int = 512
    """Scenes in the pool of renders (every shading, since score distillation encodes all)."""
    views: int = 4
    """Views per pool scene."""
    size: int = 128
    """Resolution of the pool's renders."""
    lr: float = 5e-4
    """Adam learning rate."""
    kl_weight: float = 1e-6
    """Weight of the KL term (small: the latents only need to be smooth, not Gaussian)."""
    seed: int = 0
    """Seed of the initial weights, the pool and the data stream."""


@dataclass(frozen=True)
class LatentTrainConfig:
    """How the builtin latent prior's denoiser and text encoder are trained."""

    steps: int = 6000
    """Optimizer steps."""
    batch: int = 32
    """Images per batch."""
    scenes: int = 2048
    """Scenes in the pool of 128² renders (lit: diffuse or soft)."""
    views: int = 4
    """Views per pool scene."""
    lr: float = 4e-4
    """Adam learning rate."""
    drop: float = 0.1
    """Share of prompts dropped for classifier-free guidance."""
    ema: float = 0.999
    """Decay of the exponential moving average of the weights that the prior ships (0: none)."""
    min_snr: float = 5.0
    """Min-SNR-γ loss weighting (0: the plain noise-prediction loss)."""
    focal_range: tuple[float, float] = (0.7, 1.8)
    """Focal lengths of the pool's cameras: the coarse stage's (0.7 to 1.35) and the refine
    stage's close-ups (1.2 to 1.8), whose renders score distillation hands this prior."""
    camera_drop: Annotated[float, Between(0.0, 1.0)] = 0.1
    """A camera-aware prior: share of views trained without their camera."""
    reference_drop: Annotated[float, Between(0.0, 1.0)] = 0.5
    """An image-conditioned prior: share of views trained without their reference image."""
    branch_lr_scale: Annotated[float, Between(0.0, 1000.0)] = 1.0
    """The learning rate of a prior's added branches as a multiple of `lr`."""
    shape_only: Annotated[float, Between(0.0, 1.0)] = 0.5
    """An image-conditioned prior: share of the renders given a style image that are captioned
    by their object alone."""
    reference_fit: Annotated[float, Between(0.0, 1000.0)] = 1.0
    """An image-conditioned prior: weight of the reference tokens' fit to the text encoder's
    tokens of their scene's caption (m3d.priors.builtin.reference.fit_loss), beside the
    denoising loss."""
    reference_only: bool = False
    """An image-conditioned prior: train its reference encoder alone, the denoiser and text
    encoder frozen (what it predicts without an image stays what it was, bit for bit)."""
    seed: int = 0
    """Seed of the initial weights, the pool and the data stream."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = (
        {"camera_drop": 0.0},
        {"reference_drop": 0.0},
        {"branch_lr_scale": 1.0},
        {"shape_only": 0.0},
        {"reference_fit": None},
        {"reference_only": False},
    )


# The cameras of the latent recipe's pool before it recorded `focal_range` (the coarse stage's):
# what a latent training file without that key was trained on.
FOCAL_BEFORE_CLOSEUPS = (0.7, 1.35)


class PixelRecipe:
    """The pixel prior's denoiser and text encoder, on renders drawn afresh at every step."""

    name = PIXEL_RECIPE
    prior: BuiltinPixelPrior
    cfg: TrainConfig
    modules: dict[str, nn.Module]
    """What it trains, by checkpoint name."""

    def __init__(self, prior: BuiltinPixelPrior, cfg: TrainConfig) -> None:
        self.prior, self.cfg = prior, cfg
        self.modules = trained_modules(prior, cfg.reference_only)

    @property
    def ema_decay(self) -> float:
        return self.cfg.ema

    def stored(self) -> Mapping[str, nn.Module]:
        """Every module the output file holds."""
        return self.prior.modules()

    def config(self) -> dict:
        return {"prior": self.prior.config}

    def loss(self, generator: torch.Generator) -> tuple[Tensor, dict]:
        cfg = self.cfg
        prior = self.prior
        batch = training_batch(
            generator,
            prior.image_size,
            cfg.scenes,
            cfg.views,
            mix=cfg.mix,
            references=prior.image_conditioned,
            shape_only=cfg.shape_only,
        )
        loss, fit = self.batch_loss(batch, generator)
        return loss, fitted(self.prior, fit)

    def batch_loss(self, batch: Batch, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """The loss of one batch (`training_batch`'s, on the prior's device or the CPU), and the
        reference tokens' fit in it (`dropped_references`)."""
        cfg, prior = self.cfg, self.prior
        device = prior.text_encoder.tokens.weight.device
        camera = dropped_cameras(prior, batch.cameras, cfg.camera_drop, generator)
        shown = None if batch.references is None else batch.references.to(device)
        reference, fit = dropped_references(
            prior, shown, batch.captions, cfg.reference_drop, generator
        )
        images = batch.images.to(device, non_blocking=True)
        loss = denoising_loss(prior, images, batch.prompts, generator, camera, reference)
        return loss + cfg.reference_fit * fit, fit


class VAERecipe:
    """The latent prior's autoencoder, on random crops of a pool of renders."""

    name = VAE_RECIPE
    vae: VAE
    cfg: VAETrainConfig
    modules: dict[str, nn.Module]
    pool: Pool
    ema_decay = 0.0  # the autoencoder ships its last weights

    def __init__(self, vae: VAE, cfg: VAETrainConfig, progress=None, pool_cache=None) -> None:
        self.vae, self.cfg = vae, cfg
        self.modules = {"vae": vae}
        self.pool = rendered_pool(
            cfg.scenes, cfg.views, cfg.size, cfg.seed, SHADINGS, progress, cache=pool_cache
        )

    def stored(self) -> Mapping[str, nn.Module]:
        return self.modules

    def config(self) -> dict:
        return {"vae": replace(self.vae.config, latent_scale=self.latent_scale())}

    def loss(self, generator: torch.Generator) -> tuple[Tensor, dict]:
        cfg = self.cfg
        count, size = len(self.pool.prompts), cfg.size
        indices = torch.randint(0, count, (cfg.batch,), generator=generator)
        margin = min(size // 8, (size - cfg.crop) // 2)  # crops near the centre show the object
        corner = torch.randint(
            margin, size - cfg.crop - margin + 1, (cfg.batch, 2), generator=generator
        )
        images = self.pool.batch(indices)
        crops = torch.stack(
            [
                image[:, y : y + cfg.crop, x : x + cfg.crop]
                for image, (y, x) in zip(images, corner.tolist(), strict=True)
            ]
        )
        loss, l1 = vae_loss(self.vae, crops * 2 - 1, cfg.kl_weight, generator)
        return loss, {"l1": l1.item()}

    @torch.no_grad()
    def latent_scale(self) -> float:
        """One over the standard deviation of latent means of the first 256 pool images."""
        images = self.pool.batch(torch.arange(min(256, len(self.pool.prompts))))
        means = torch.cat([self.vae.encode(chunk * 2 - 1)[0] for chunk in images.split(32)])
        return float(1 / means.std().clamp_min(1e-6))


class LatentRecipe:
    """The latent prior's denoiser and text encoder, on the frozen VAE's latents of a pool."""

    name = LATENT_RECIPE
    prior: BuiltinLatentPrior
    cfg: LatentTrainConfig
    modules: dict[str, nn.Module]
    latents: Tensor
    prompts: tuple[str, ...]

    def __init__(
        self,
        prior: BuiltinLatentPrior,
        cfg: LatentTrainConfig,
        progress=None,
        pool_cache=None,
        pool_maker=None,
    ) -> None:
        """`pool_maker(prior, cfg, progress, cache)` gives the renders to train on (default
        `pool_of`: rendered here, or read from the `pool_cache` folder)."""
        self.prior, self.cfg = prior, cfg
        self.modules = trained_modules(prior, cfg.reference_only)
        pool = (pool_maker or pool_of)(prior, cfg, progress, pool_cache)
        if not prior.config.latent_std:  # a new prior: measure its latent statistics first
            prior.config = replace(prior.config, **_latent_statistics(prior, pool))
        with torch.no_grad():
            self.latents = torch.cat(
                [
                    prior.encode_images(pool.batch(i))
                    for i in torch.arange(len(pool.prompts)).split(64)
                ]
            )
        self.prompts, self.cameras = pool.prompts, pool.cameras
        self.references = pool.references  # uint8, when the prior reads them
        self.shape_prompts = shape_prompts(pool, cfg.views)

    @property
    def ema_decay(self) -> float:
        return self.cfg.ema

    def stored(self) -> Mapping[str, nn.Module]:
        """The trained modules and the frozen autoencoder."""
        return self.prior.modules()

    def config(self) -> dict:
        return {"prior": self.prior.config}

    def loss(self, generator: torch.Generator) -> tuple[Tensor, dict]:
        cfg = self.cfg
        indices = torch.randint(0, len(self.prompts), (cfg.batch,), generator=generator)
        dropped = (torch.rand(cfg.batch, generator=generator) < cfg.drop).tolist()
        prompts = [
            "" if d else self.prompts[i] for i, d in zip(indices.tolist(), dropped, strict=True)
        ]
        if cfg.shape_only and self.references is not None:
            shaped = (torch.rand(cfg.batch, generator=generator) < cfg.shape_only).tolist()
            for k, (i, d, s) in enumerate(zip(indices.tolist(), dropped, shaped, strict=True)):
                if s and not d and self.shape_prompts[i] is not None:
                    prompts[k] = self.shape_prompts[i]
        latents = self.latents[indices]
        camera = dropped_cameras(self.prior, self.cameras[indices], cfg.camera_drop, generator)
        shown = None if self.references is None else self.references[indices].float() / 255
        shown = None if shown is None else shown.to(latents.device)
        captions = [self.prompts[i] for i in indices.tolist()]
        reference, fit = dropped_references(
            self.prior, shown, captions, cfg.reference_drop, generator
        )
        loss = noise_prediction_loss(
            self.prior, latents, prompts, generator, cfg.min_snr, camera, reference
        )
        return loss + cfg.reference_fit * fit, fitted(self.prior, fit)


def trained_modules(prior, reference_only: bool) -> dict[str, nn.Module]:
    """What a prior recipe trains, by checkpoint name: every module but a latent prior's
    autoencoder, or the reference encoder alone (the others then frozen)."""
    if reference_only and not prior.image_conditioned:
        raise InputError("reference_only: this prior reads no reference images; add --reference")
    trained = {name: m for name, m in prior.modules().items() if name != "vae"}
    if reference_only:
        trained = {"reference_encoder": trained["reference_encoder"]}
    for name, module in prior.modules().items():
        if name not in trained:
            module.requires_grad_(False).eval()
    return trained


def shape_prompts(pool: Pool, views: int) -> list[str | None]:
    """Each pool render's prompt captioned by its object alone (training.pools.shape_caption)
    where its reference is a style image (one image for all the views of its scene, as
    training.pools.reference draws them), else None; all None for a pool without references."""
    if pool.references is None:
        return [None] * len(pool.prompts)
    scenes = pool.references.reshape(-1, views, *pool.references.shape[1:])
    styled = (scenes == scenes[:, :1]).flatten(2).all(2).all(1).tolist()
    return [
        shape_caption(parse(prompt), prompt) if styled[i // views] else None
        for i, prompt in enumerate(pool.prompts)
    ]


def pool_of(prior: BuiltinLatentPrior, cfg: LatentTrainConfig, progress=None, cache=None) -> Pool:
    """The pool of renders a latent recipe of `cfg` trains `prior` on (rendered, or read from
    the `cache` folder)."""
    return rendered_pool(
        cfg.scenes,
        cfg.views,
        prior.image_size,
        cfg.seed,
        PRIOR_SHADINGS,
        progress,
        replace(COARSE_CAMERAS, focal_range=tuple(cfg.focal_range)),
        cache=cache,
        references=prior.image_conditioned,
    )


def dropped_cameras(prior, cameras: Tensor, drop: float, generator: torch.Generator):
    """What a recipe gives its prior of a batch's cameras: None for a prior that reads none
    (nothing drawn, so camera-free runs draw what they drew before), else the cameras with a
    `drop` share of rows set to no camera (zeros)."""
    if not prior.camera_aware:
        return None
    kept = torch.rand(len(cameras), generator=generator) >= drop
    return cameras * kept[:, None].to(cameras.dtype)


def fitted(prior, fit: Tensor) -> dict[str, float]:
    """A step's metrics besides its loss: an image-conditioned prior's reference fit."""
    return {"fit": float(fit.detach())} if prior.image_conditioned else {}


def dropped_references(
    prior, images: Tensor | None, captions, drop: float, generator: torch.Generator
) -> tuple[Tensor | None, Tensor]:
    """What a recipe gives its prior of a batch's reference images, and their tokens' fit to
    the text encoder's tokens of `captions` (each image's own caption: what the reference stands
    for; m3d.priors.builtin.reference.fit_loss): None and 0 for a prior without image
    conditioning (nothing drawn), else the tokens (differentiable in the encoder) with a `drop`
    share of rows set to no reference (zeros)."""
    if not prior.image_conditioned:
        return None, torch.zeros(())
    kept = torch.rand(len(images), generator=generator) >= drop
    tokens = prior.encode_references(images)
    with torch.no_grad():  # the target: no graph through the text encoder
        target = prior.encode_prompts(captions, []).cond
    fit = fit_loss(tokens, target)
    return tokens * kept[:, None, None].to(images.device, images.dtype), fit


@torch.no_grad()
def _latent_statistics(prior: BuiltinLatentPrior, pool, count: int = 512) -> dict:
    """Per-channel mean and standard deviation of the VAE's latent means of pool images."""
    images = pool.batch(torch.arange(min(count, len(pool.prompts))))
    means = torch.cat([prior.vae.encode(chunk * 2 - 1)[0] for chunk in images.split(64)])
    return {
        "latent_mean": tuple(means.mean((0, 2, 3)).tolist()),
        "latent_std": tuple(means.std(dim=(0, 2, 3)).clamp_min(1e-6).tolist()),
    }


def latent_config_around(
    vae: VAEConfig, camera: bool = False, reference: bool = False
) -> LatentConfig:
    """The config of a fresh latent prior around an autoencoder of config `vae`."""
    return LatentConfig(
        vae_width=vae.width,
        vae_blocks=vae.blocks,
        latent_channels=vae.latent_channels,
        camera=camera,
        reference=reference,
    )


def latent_prior_from_vae(
    vae: VAE, camera: bool = False, reference: bool = False
) -> BuiltinLatentPrior:
    """A fresh latent prior around a trained autoencoder (whose weights it copies)."""
    prior = BuiltinLatentPrior(latent_config_around(vae.config, camera, reference))
    prior.vae.load_state_dict(vae.state_dict())
    prior.vae.requires_grad_(False)
    return prior


Recipe = PixelRecipe | VAERecipe | LatentRecipe

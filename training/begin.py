"""Where a training run of `python -m training` begins: a fresh run of a recipe, or the run kept
in a prior file that `--resume` names; and the report of a pool's rendering on stderr."""

from dataclasses import dataclass

import click

from m3d.cli.common import verbosity
from m3d.cli.io import read_checkpoint
from m3d.errors import InputError
from m3d.priors.builtin.model import LATENT_RECIPE, PIXEL_RECIPE, VAE_RECIPE

COMMANDS = {"pixel": PIXEL_RECIPE, "vae": VAE_RECIPE, "latent": LATENT_RECIPE}
"""The recipe (the stage its files record) each `python -m training KIND` runs."""


@dataclass(frozen=True)
class Start:
    """How a fresh run begins (the options of `python -m training KIND` without --resume)."""

    size: int = 32
    """Image size of a new pixel prior."""
    widths: tuple[int, int, int] | None = None
    """The U-Net's three widths of a new pixel prior (None: BuiltinConfig's)."""
    seed: int = 0
    vae_path: str | None = None
    """The autoencoder file a new latent prior is built around."""
    steps: int | None = None
    """Steps in all (None: the recipe's)."""
    focal_range: tuple[float, float] | None = None
    """A latent recipe's pool cameras (None: the recipe's)."""
    pool_cache: str | None = None
    init_path: str | None = None
    """A prior file whose weights the run starts from (a fine-tune)."""
    mix: str | None = None
    """The pixel recipe's scene mix (None: the recipe's)."""
    camera: bool = False
    """A camera-aware prior (with `init_path`: a camera branch at zero is added to it)."""
    reference: bool = False
    """An image-conditioned prior (with `init_path`: a fresh reference encoder is added)."""
    reference_only: bool = False
    """Train the reference encoder alone (the recipes' `reference_only`)."""
    branch_lr_scale: float | None = None
    """The added branches' learning rate as a multiple of the recipe's (None: the recipe's)."""


def new_run(kind: str, start: Start, progress, pool_maker=None):
    """A fresh run of the recipe of `kind` (a latent prior starts from the autoencoder file
    `vae_path` and inherits its lineage; either prior from the weights of the prior file
    `init_path`, if given, inheriting its lineage: a fine-tune); `pool_maker` renders a latent
    recipe's pool (LatentRecipe)."""
    import torch

    from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior
    from m3d.priors.builtin.vae import VAE
    from training.recipes import (
        LatentRecipe,
        LatentTrainConfig,
        PixelRecipe,
        TrainConfig,
        VAERecipe,
        VAETrainConfig,
        latent_prior_from_vae,
    )
    from training.run import autoencoder
    from training.run import start as begin

    total = {"steps": start.steps} if start.steps else {}
    if start.reference_only:
        total["reference_only"] = True
    if start.branch_lr_scale is not None and kind != "vae":
        total["branch_lr_scale"] = start.branch_lr_scale
    seed, pool_cache = start.seed, start.pool_cache
    torch.manual_seed(seed)
    if start.widths is not None and (kind != "pixel" or start.init_path is not None):
        raise InputError("--widths: only a new pixel prior; a fine-tune keeps its file's widths")
    if kind == "pixel":
        cfg = TrainConfig(seed=seed, **total, **({"mix": start.mix} if start.mix else {}))
        if start.init_path is not None:
            prior, lineage = initial_prior(start.init_path, "pixel", start.camera, start.reference)
            return begin(PixelRecipe(prior, cfg), lineage)
        shape = {"widths": tuple(start.widths)} if start.widths else {}
        config = BuiltinConfig(
            image_size=start.size, camera=start.camera, reference=start.reference, **shape
        )
        if problems := config.problems():
            given = f"--size {start.size}" + (f" --widths {start.widths}" if shape else "")
            raise InputError(f"{given}: {'; '.join(problems)}")
        return begin(PixelRecipe(BuiltinPixelPrior(config), cfg))
    if kind == "vae":
        cfg = VAETrainConfig(seed=seed, **total)
        return begin(VAERecipe(VAE(), cfg, progress, pool_cache))
    cameras = {"focal_range": tuple(start.focal_range)} if start.focal_range else {}
    cfg = LatentTrainConfig(seed=seed, **cameras, **total)
    if start.init_path is not None:
        if start.vae_path is not None:
            raise InputError("--vae: a fine-tune keeps the autoencoder of its --init file")
        prior, lineage = initial_prior(start.init_path, "latent", start.camera, start.reference)
        return begin(LatentRecipe(prior, cfg, progress, pool_cache, pool_maker), lineage)
    if start.vae_path is None:
        raise InputError("train latent needs the autoencoder: pass --vae FILE from `train vae`")
    checkpoint = read_checkpoint(start.vae_path, ("prior",), needed_by="--vae")
    (record,) = checkpoint.manifest.lineage[-1:] or (None,)
    if record is None or record.stage != VAE_RECIPE:
        raise InputError(f"{start.vae_path}: not an autoencoder written by `train vae`")
    vae = autoencoder(record, checkpoint.tensors, start.vae_path)
    prior = latent_prior_from_vae(vae, start.camera, start.reference)
    return begin(LatentRecipe(prior, cfg, progress, pool_cache, pool_maker), (record,))


def initial_prior(path: str, space: str, camera: bool = False, reference: bool = False):
    """The prior of `space` a fine-tune starts from (the weights of a trained or shipped prior
    file, its moving average where it keeps one; a latent prior's autoencoder stays frozen), and
    the lineage it inherits. With `camera` (`reference`), a camera-aware (image-conditioned)
    prior: the file's, or the file's weights with the branch added at zero (so that it
    predicts what they did)."""
    from m3d.priors.builtin.model import load_builtin_prior, with_branches

    checkpoint = read_checkpoint(path, ("prior",), needed_by="--init")
    prior = load_builtin_prior(checkpoint, path)  # a shipped file's weights are its average
    if prior.space != space:
        raise InputError(f"--init {path}: a {prior.space} prior; give a {space} prior file")
    if (camera and not prior.camera_aware) or (reference and not prior.image_conditioned):
        prior = with_branches(prior, camera, reference)
    for name, module in prior.modules().items():
        module.requires_grad_(name != "vae").train(name != "vae")
    return prior, checkpoint.manifest.lineage


def resumed_run(kind: str, path: str, progress, **changes):
    """The run kept in the prior file `path`, which `python -m training KIND` must have written;
    `changes` (steps, focal_range, pool_cache) go to training.run.from_checkpoint."""
    from training.run import from_checkpoint

    checkpoint = read_checkpoint(path, ("prior",), needed_by="--resume")
    run = from_checkpoint(checkpoint, path, progress, **changes)
    if run.recipe.name != COMMANDS[kind]:
        raise InputError(f"{path}: written by {run.recipe.name}, not train {kind}")
    return run


def pool_reporter(kind: str):
    """The `progress` of a pool's rendering: a line on stderr every tenth of it."""

    def report(done: int, total: int) -> None:
        if verbosity() >= 0 and (done == total or done % max(1, total // 10) == 0):
            click.echo(f"train {kind}: rendered {done}/{total} pool scenes", err=True)

    return report

"""Where a training run of `python -m training` begins: a fresh run of a recipe, or the run kept
in a prior file that `--resume` names; and the report of a pool's rendering on stderr."""

import click

from m3d.cli.common import verbosity
from m3d.cli.io import read_checkpoint
from m3d.errors import InputError
from m3d.priors.builtin.model import LATENT_RECIPE, PIXEL_RECIPE, VAE_RECIPE

COMMANDS = {"pixel": PIXEL_RECIPE, "vae": VAE_RECIPE, "latent": LATENT_RECIPE}
"""The recipe (the stage its files record) each `python -m training KIND` runs."""


def new_run(
    kind: str,
    size: int,
    seed: int,
    vae_path: str | None,
    progress,
    steps: int | None = None,
    focal_range=None,
    pool_cache=None,
    init_path: str | None = None,
    mix: str | None = None,
):
    """A fresh run of the recipe of `kind` (a latent prior starts from the autoencoder file
    `vae_path` and inherits its lineage; either prior from the weights of the prior file
    `init_path`, if given, inheriting its lineage: a fine-tune)."""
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
    from training.run import autoencoder, start

    total = {"steps": steps} if steps else {}
    torch.manual_seed(seed)
    if kind == "pixel":
        cfg = TrainConfig(seed=seed, **total, **({"mix": mix} if mix else {}))
        if init_path is not None:
            prior, lineage = initial_prior(init_path, "pixel")
            return start(PixelRecipe(prior, cfg), lineage)
        config = BuiltinConfig(image_size=size)
        if problems := config.problems():
            raise InputError(f"--size {size}: {'; '.join(problems)}")
        return start(PixelRecipe(BuiltinPixelPrior(config), cfg))
    if kind == "vae":
        cfg = VAETrainConfig(seed=seed, **total)
        return start(VAERecipe(VAE(), cfg, progress, pool_cache))
    cameras = {"focal_range": tuple(focal_range)} if focal_range else {}
    cfg = LatentTrainConfig(seed=seed, **cameras, **total)
    if init_path is not None:
        if vae_path is not None:
            raise InputError("--vae: a fine-tune keeps the autoencoder of its --init file")
        prior, lineage = initial_prior(init_path, "latent")
        return start(LatentRecipe(prior, cfg, progress, pool_cache), lineage)
    if vae_path is None:
        raise InputError("train latent needs the autoencoder: pass --vae FILE from `train vae`")
    checkpoint = read_checkpoint(vae_path, ("prior",), needed_by="--vae")
    (record,) = checkpoint.manifest.lineage[-1:] or (None,)
    if record is None or record.stage != VAE_RECIPE:
        raise InputError(f"{vae_path}: not an autoencoder written by `train vae`")
    prior = latent_prior_from_vae(autoencoder(record, checkpoint.tensors, vae_path))
    return start(LatentRecipe(prior, cfg, progress, pool_cache), (record,))


def initial_prior(path: str, space: str):
    """The prior of `space` a fine-tune starts from (the weights of a trained or shipped prior
    file, its moving average where it keeps one; a latent prior's autoencoder stays frozen), and
    the lineage it inherits."""
    from m3d.priors.builtin.model import load_builtin_prior

    checkpoint = read_checkpoint(path, ("prior",), needed_by="--init")
    prior = load_builtin_prior(checkpoint, path)  # a shipped file's weights are its average
    if prior.space != space:
        raise InputError(f"--init {path}: a {prior.space} prior; give a {space} prior file")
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

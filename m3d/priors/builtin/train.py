"""Training the builtin priors: ``python -m m3d.priors.builtin.train {pixel,vae,latent}``.

Runs a recipe of m3d.priors.builtin.recipes, reports progress on stderr, saves a resumable
`prior` checkpoint every ``--save-every`` steps and on Ctrl-C or SIGTERM, and resumes from one with
``--resume`` to the same result as an uninterrupted run.

    python -m m3d.priors.builtin.train pixel --steps 12000 -o pixel.prior
    python -m m3d.priors.builtin.train vae -o vae.prior
    python -m m3d.priors.builtin.train latent --vae vae.prior -o latent.prior
    python -m m3d.priors.builtin.train pixel -o pixel.prior --resume pixel.prior --overwrite
"""

import time
from dataclasses import replace

import click
import torch

from m3d.cli.common import (
    CONTEXT_SETTINGS,
    Terminated,
    kept_on_interrupt,
    run,
    verbosity_options,
)
from m3d.cli.io import Output, read_checkpoint
from m3d.cli.progress import command_progress
from m3d.errors import CheckpointError, InputError
from m3d.formats.checkpoint import Checkpoint, checkpoint_to_bytes
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior, load_weights
from m3d.priors.builtin.recipes import (
    FOCAL_BEFORE_CLOSEUPS,
    LatentRecipe,
    LatentTrainConfig,
    PixelRecipe,
    TrainConfig,
    VAERecipe,
    VAETrainConfig,
    latent_prior_from_vae,
)
from m3d.priors.builtin.vae import VAE, VAEConfig
from m3d.stages.config import config_from_dict, config_to_dict
from m3d.stages.progress import ProgressEvent

TRAIN_CONFIGS = {
    "train-pixel": TrainConfig,
    "train-vae": VAETrainConfig,
    "train-latent": LatentTrainConfig,
}


def named_parameters(recipe) -> dict[str, torch.nn.Parameter]:
    """The parameters a recipe trains, by checkpoint name."""
    return {
        f"{name}.{key}": p
        for name, module in recipe.modules.items()
        for key, p in module.named_parameters()
    }


def stored_tensors(recipe) -> dict[str, torch.Tensor]:
    """Every weight the recipe's output holds (a latent prior also keeps its frozen VAE)."""
    modules = recipe.prior.modules() if hasattr(recipe, "prior") else recipe.modules
    return {
        f"{name}.{key}": value.detach()
        for name, module in modules.items()
        for key, value in module.state_dict().items()
    }


def moving_average(recipe, stored: dict[str, torch.Tensor] | None = None):
    """The recipe's moving average of its trained weights (checkpoint names): `stored` (from a
    checkpoint) where given, else the current weights; None when its config keeps none."""
    if not getattr(recipe.cfg, "ema", 0.0):
        return None
    params = named_parameters(recipe)
    if stored and all(f"ema.{name}" in stored for name in params):
        return {name: stored[f"ema.{name}"].float().clone() for name in params}
    return {name: p.detach().clone() for name, p in params.items()}


def train(recipe, optimizer, start: int, stop: int, total: int, progress) -> int:
    """Run steps `start`..`stop`; returns the next step (also kept in `recipe.done`, so that an
    interrupted run saves the step its weights have reached). Updates `recipe.ema`, if any."""
    params = named_parameters(recipe)
    if not hasattr(recipe, "ema"):  # a fresh run averages from its initial weights
        recipe.ema = moving_average(recipe)
    ema = recipe.ema
    for step in range(start, stop):
        loss, metrics = recipe.loss(step)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if ema is not None:
            with torch.no_grad():
                for name, average in ema.items():
                    average.lerp_(params[name].detach(), 1 - recipe.cfg.ema)
        recipe.done = step + 1
        progress(ProgressEvent(step=step + 1, total=total, metrics={"loss": loss.item(), **metrics}))
    return stop


def to_checkpoint(recipe, optimizer, step: int, seconds: float, earlier=()) -> Checkpoint:
    record, optim_tensors = pack_optimizer(optimizer, named_parameters(recipe))
    config = {k: config_to_dict(v) for k, v in recipe.config().items()}
    config |= {"train": config_to_dict(recipe.cfg), "step": step}
    manifest = Manifest(
        kind="prior",
        seed=recipe.cfg.seed,
        optimizer=record,
        lineage=(*earlier, StageRecord(recipe.name, config, iterations=step, seconds=seconds)),
    )
    averaged = {f"ema.{k}": v.clone() for k, v in (getattr(recipe, "ema", None) or {}).items()}
    return Checkpoint(manifest, stored_tensors(recipe) | averaged | optim_tensors)


def from_checkpoint(
    checkpoint: Checkpoint, source: str, progress=None, focal_range=None, pool_cache=None
):
    """Recipe (its modules in training mode), optimizer, next step and seconds spent;
    `focal_range` replaces a latent recipe's cameras from here on (fine-tuning on new views),
    `pool_cache` is the folder that keeps rendered pools between runs."""
    record = checkpoint.manifest.lineage[-1] if checkpoint.manifest.lineage else None
    if record is None or record.stage not in TRAIN_CONFIGS:
        raise CheckpointError(f"{source}: not a file written by a builtin training recipe")
    recorded = dict(record.config["train"])
    if record.stage == "train-latent":  # files from before the close-ups trained on these
        recorded.setdefault("focal_range", list(FOCAL_BEFORE_CLOSEUPS))
        if focal_range is not None:
            recorded["focal_range"] = list(focal_range)
    cfg = config_from_dict(TRAIN_CONFIGS[record.stage], recorded, source)
    if record.stage == "train-pixel":
        prior = BuiltinPixelPrior(config_from_dict(BuiltinConfig, record.config["prior"], source))
        recipe = PixelRecipe(prior, cfg)
    elif record.stage == "train-vae":
        vae = VAE(config_from_dict(VAEConfig, record.config["vae"], source))
        load_weights(vae, "vae", checkpoint.tensors, source)
        recipe = VAERecipe(vae, cfg, progress, pool_cache)
    else:
        from m3d.priors.builtin.model import load_builtin_prior

        prior = load_builtin_prior(checkpoint, source)
        prior.vae.requires_grad_(False)
        recipe = LatentRecipe(prior, cfg, progress, pool_cache)
    for name, module in recipe.modules.items():
        load_weights(module, name, checkpoint.tensors, source)
        module.requires_grad_(True).train()
    params = named_parameters(recipe)
    optimizer = torch.optim.Adam(params.values(), lr=cfg.lr)
    unpack_optimizer(optimizer, params, checkpoint.manifest.optimizer, checkpoint.tensors, source)
    recipe.ema = moving_average(recipe, checkpoint.tensors)
    earlier = checkpoint.manifest.lineage[:-1]
    return recipe, optimizer, int(record.config["step"]), record.seconds, earlier


def new_recipe(
    kind: str,
    size: int,
    seed: int,
    vae_path: str | None,
    progress,
    focal_range=None,
    pool_cache=None,
):
    """A fresh recipe of `kind` and the lineage its output inherits."""
    torch.manual_seed(seed)
    if kind == "pixel":
        return PixelRecipe(
            BuiltinPixelPrior(BuiltinConfig(image_size=size)), TrainConfig(seed=seed)
        ), ()
    if kind == "vae":
        return VAERecipe(VAE(), VAETrainConfig(seed=seed), progress, pool_cache), ()
    if vae_path is None:
        raise InputError("train latent needs the autoencoder: pass --vae FILE from `train vae`")
    checkpoint = read_checkpoint(vae_path, ("prior",), needed_by="--vae")
    (record,) = checkpoint.manifest.lineage[-1:] or (None,)
    if record is None or record.stage != "train-vae":
        raise InputError(f"{vae_path}: not an autoencoder written by `train vae`")
    vae = VAE(config_from_dict(VAEConfig, record.config["vae"], vae_path))
    load_weights(vae, "vae", checkpoint.tensors, vae_path)
    prior = latent_prior_from_vae(vae)
    cameras = {"focal_range": tuple(focal_range)} if focal_range else {}
    cfg = LatentTrainConfig(seed=seed, **cameras)
    return LatentRecipe(prior, cfg, progress, pool_cache), (record,)


@click.command(context_settings=CONTEXT_SETTINGS)
@click.argument("kind", type=click.Choice(["pixel", "vae", "latent"]))
@click.option("-o", "--output", "output_path", required=True, help="The prior file to write.")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")
@click.option(
    "--steps", type=click.IntRange(1), default=None, help="Optimizer steps [default: the recipe's]."
)
@click.option(
    "--size", type=click.IntRange(8, 128), default=32, show_default=True, help="Image size (pixel)."
)
@click.option("--vae", "vae_path", default=None, help="The autoencoder a new latent prior uses.")
@click.option(
    "--save-every",
    type=click.IntRange(1),
    default=500,
    show_default=True,
    help="Steps between saves.",
)
@click.option("--resume", "resume_path", default=None, help="Continue from this prior file.")
@click.option(
    "--focal-range",
    type=(click.FloatRange(0.1), click.FloatRange(0.1)),
    default=None,
    help="Latent: focal lengths of the pool's cameras [default: the recipe's, 0.7 1.8].",
)
@click.option(
    "--pool-cache",
    "pool_cache",
    type=click.Path(file_okay=False),
    default=None,
    help="VAE and latent: keep the rendered pool in this folder, and read it from there when "
    "an earlier run rendered the same one (a resume then starts at once; the latent pool "
    "takes about 400 MB).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of weights and data.")
@verbosity_options
def main(
    kind,
    output_path,
    overwrite,
    steps,
    size,
    vae_path,
    save_every,
    resume_path,
    focal_range,
    pool_cache,
    seed,
) -> None:
    """Train a builtin prior (or the latent prior's autoencoder) on world renders.

    \b
    Examples:
      python -m m3d.priors.builtin.train pixel --steps 12000 -o pixel.prior
      python -m m3d.priors.builtin.train vae -o vae.prior
      python -m m3d.priors.builtin.train latent --vae vae.prior -o latent.prior
      python -m m3d.priors.builtin.train pixel -o pixel.prior --resume pixel.prior --overwrite
      python -m m3d.priors.builtin.train latent --resume old.prior --focal-range 0.7 1.8 \\
          --steps 18000 -o tuned.prior
      python -m m3d.priors.builtin.train latent --resume tuned.prior -o tuned.prior \\
          --overwrite --pool-cache ~/.cache/m3d/pools
    """
    if focal_range and kind != "latent":
        raise InputError(f"--focal-range: only the latent recipe has cameras to set, not {kind}")
    if pool_cache and kind == "pixel":
        raise InputError("--pool-cache: the pixel recipe renders its images at every step, no pool")
    Output.prepare(output_path, binary=True, overwrite=overwrite)  # refuse now, not at a save
    with command_progress(f"train {kind}") as progress:
        pool_progress = _pool_reporter(kind)
        if resume_path:
            checkpoint = read_checkpoint(resume_path, ("prior",), needed_by="--resume")
            recipe, optimizer, start, spent, earlier = from_checkpoint(
                checkpoint, resume_path, pool_progress, focal_range, pool_cache
            )
            if recipe.name != f"train-{kind}":
                raise InputError(f"{resume_path}: written by {recipe.name}, not train {kind}")
        else:
            recipe, earlier = new_recipe(
                kind, size, seed, vae_path, pool_progress, focal_range, pool_cache
            )
            optimizer = torch.optim.Adam(named_parameters(recipe).values(), lr=recipe.cfg.lr)
            start, spent = 0, 0.0
        recipe.cfg = replace(recipe.cfg, steps=steps or recipe.cfg.steps)
        total, began, recipe.done = recipe.cfg.steps, time.monotonic(), start

        def save() -> None:
            seconds = spent + time.monotonic() - began
            checkpoint = to_checkpoint(recipe, optimizer, recipe.done, seconds, earlier)
            Output.prepare(output_path, binary=True, overwrite=True).write(
                checkpoint_to_bytes(checkpoint)
            )

        try:
            while recipe.done < total:
                stop = min(recipe.done + save_every, total)
                train(recipe, optimizer, recipe.done, stop, total, progress)
                save()
        except (KeyboardInterrupt, Terminated):  # keep what was learned; resume from here
            save()
            kept_on_interrupt(
                f"saved {output_path} at step {recipe.done}; continue it with --resume "
                f"{output_path} --overwrite"
            )
            raise


def _pool_reporter(kind: str):
    from m3d.cli.common import verbosity

    def report(done: int, total: int) -> None:
        if verbosity() >= 0 and (done == total or done % max(1, total // 10) == 0):
            click.echo(f"train {kind}: rendered {done}/{total} pool scenes", err=True)

    return report


if __name__ == "__main__":
    run(main)

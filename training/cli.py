"""Training the builtin priors: ``python -m training {pixel,vae,latent}``.

Runs a recipe of training.recipes, reports progress on stderr, saves a resumable `prior`
checkpoint every ``--save-every`` steps and on Ctrl-C or SIGTERM, and resumes from one with
``--resume`` to the same result as an uninterrupted run.

    python -m training pixel --steps 12000 -o pixel.prior
    python -m training vae -o vae.prior
    python -m training latent --vae vae.prior -o latent.prior
    python -m training pixel -o pixel.prior --resume pixel.prior --overwrite
"""

import click

from m3d.cli.common import CONTEXT_SETTINGS, kept_on_interrupt, verbosity, verbosity_options
from m3d.cli.io import Output, read_checkpoint
from m3d.errors import InputError


def new_run(
    kind: str,
    size: int,
    seed: int,
    vae_path: str | None,
    progress,
    steps: int | None = None,
    focal_range=None,
    pool_cache=None,
):
    """A fresh run of the recipe of `kind` (a latent prior starts from the autoencoder file
    `vae_path` and inherits its lineage)."""
    import torch

    from m3d.priors.builtin.model import VAE_RECIPE, BuiltinConfig, BuiltinPixelPrior, load_weights
    from m3d.priors.builtin.vae import VAE, VAEConfig
    from m3d.stages.config import config_from_dict
    from training.recipes import (
        LatentRecipe,
        LatentTrainConfig,
        PixelRecipe,
        TrainConfig,
        VAERecipe,
        VAETrainConfig,
        latent_prior_from_vae,
    )
    from training.run import start

    total = {"steps": steps} if steps else {}
    torch.manual_seed(seed)
    if kind == "pixel":
        prior = BuiltinPixelPrior(BuiltinConfig(image_size=size))
        return start(PixelRecipe(prior, TrainConfig(seed=seed, **total)))
    if kind == "vae":
        cfg = VAETrainConfig(seed=seed, **total)
        return start(VAERecipe(VAE(), cfg, progress, pool_cache))
    if vae_path is None:
        raise InputError("train latent needs the autoencoder: pass --vae FILE from `train vae`")
    checkpoint = read_checkpoint(vae_path, ("prior",), needed_by="--vae")
    (record,) = checkpoint.manifest.lineage[-1:] or (None,)
    if record is None or record.stage != VAE_RECIPE:
        raise InputError(f"{vae_path}: not an autoencoder written by `train vae`")
    vae = VAE(config_from_dict(VAEConfig, record.config["vae"], vae_path))
    load_weights(vae, "vae", checkpoint.tensors, vae_path)
    prior = latent_prior_from_vae(vae)
    cameras = {"focal_range": tuple(focal_range)} if focal_range else {}
    cfg = LatentTrainConfig(seed=seed, **cameras, **total)
    return start(LatentRecipe(prior, cfg, progress, pool_cache), (record,))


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
      python -m training pixel --steps 12000 -o pixel.prior
      python -m training vae -o vae.prior
      python -m training latent --vae vae.prior -o latent.prior
      python -m training pixel -o pixel.prior --resume pixel.prior --overwrite
      python -m training latent --resume old.prior --focal-range 0.7 1.8 \\
          --steps 18000 -o tuned.prior
      python -m training latent --resume tuned.prior -o tuned.prior \\
          --overwrite --pool-cache ~/.cache/m3d/pools
    """
    if focal_range and kind != "latent":
        raise InputError(f"--focal-range: only the latent recipe has cameras to set, not {kind}")
    if pool_cache and kind == "pixel":
        raise InputError("--pool-cache: the pixel recipe renders its images at every step, no pool")
    from m3d.cli.progress import command_progress
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.priors.builtin.model import LATENT_RECIPE, PIXEL_RECIPE, VAE_RECIPE
    from m3d.stages.loop import INTERRUPTIONS
    from training.run import from_checkpoint, train

    Output.prepare(output_path, binary=True, overwrite=overwrite)  # refuse now, not at a save
    with command_progress(f"train {kind}") as progress:
        pool_progress = _pool_reporter(kind)
        if resume_path:
            checkpoint = read_checkpoint(resume_path, ("prior",), needed_by="--resume")
            run = from_checkpoint(
                checkpoint,
                resume_path,
                pool_progress,
                steps=steps,
                focal_range=focal_range,
                pool_cache=pool_cache,
            )
            if (
                run.recipe.name
                != {"pixel": PIXEL_RECIPE, "vae": VAE_RECIPE, "latent": LATENT_RECIPE}[kind]
            ):
                raise InputError(f"{resume_path}: written by {run.recipe.name}, not train {kind}")
        else:
            run = new_run(kind, size, seed, vae_path, pool_progress, steps, focal_range, pool_cache)

        def save(current) -> None:
            data = checkpoint_to_bytes(current.checkpoint())
            Output.prepare(output_path, binary=True, overwrite=True).write(data)

        try:
            train(run, progress, on_save=save, save_every=save_every)
        except INTERRUPTIONS:  # the loop saved what was learned; resume from there
            kept_on_interrupt(
                f"saved {output_path} at step {run.iteration}; continue it with --resume "
                f"{output_path} --overwrite"
            )
            raise
        if run.iteration % save_every:  # the last steps since a save
            save(run)


def _pool_reporter(kind: str):
    def report(done: int, total: int) -> None:
        if verbosity() >= 0 and (done == total or done % max(1, total // 10) == 0):
            click.echo(f"train {kind}: rendered {done}/{total} pool scenes", err=True)

    return report

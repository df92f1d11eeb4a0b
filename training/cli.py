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

from m3d.cli.common import CONTEXT_SETTINGS, kept_on_interrupt, verbosity_options
from m3d.cli.io import Output
from m3d.cli.options import Finite, count, seed_option
from m3d.errors import InputError
from training.pools import MIXES


@click.command(context_settings=CONTEXT_SETTINGS)
@click.argument("kind", type=click.Choice(["pixel", "vae", "latent"]))
@click.option("-o", "--output", "output_path", required=True, help="The prior file to write.")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")
@click.option(
    "--steps", type=count(), default=None, help="Optimizer steps [default: the recipe's]."
)
@click.option(
    "--size", type=click.IntRange(8, 128), default=32, show_default=True, help="Image size (pixel)."
)
@click.option(
    "--widths",
    type=(click.IntRange(1, 1024),) * 3,
    default=None,
    metavar="W1 W2 W3",
    help="Channels of a new pixel prior's three U-Net levels [default: 32 64 128].",
)
@click.option("--vae", "vae_path", default=None, help="The autoencoder a new latent prior uses.")
@click.option(
    "--save-every",
    type=count(),
    default=500,
    show_default=True,
    help="Steps between saves.",
)
@click.option("--resume", "resume_path", default=None, help="Continue from this prior file.")
@click.option(
    "--init",
    "init_path",
    default=None,
    help="Start a new run (a fine-tune) from the weights of this prior file, shipped or "
    "trained, with a fresh optimizer.",
)
@click.option(
    "--mix",
    type=click.Choice(MIXES),
    default=None,
    help="Pixel: draw every training caption equally often (captions, the default) or every "
    "object (objects: composites and plain primitives far more often).",
)
@click.option(
    "--camera",
    is_flag=True,
    help="A camera-aware prior: each view's camera conditions the denoiser beside its prompt "
    "(with --init: a camera branch that starts at zero is added to the file's weights).",
)
@click.option(
    "--reference",
    is_flag=True,
    help="An image-conditioned prior: it learns to read a style or content image of each view "
    "beside its prompt (with --init: a fresh reference encoder is added to the file's weights).",
)
@click.option(
    "--reference-only",
    is_flag=True,
    help="With --init and --reference: train the reference encoder alone, the file's denoiser "
    "and text encoder frozen (what it predicts without an image stays the file's, bit for bit).",
)
@click.option(
    "--branch-lr-scale",
    type=Finite(0.0),
    default=None,
    help="The learning rate of a prior's added branches (camera, reference) as a multiple of "
    "the recipe's [default: the recipe's, 1].",
)
@click.option(
    "--focal-range",
    type=(Finite(0.1), Finite(0.1)),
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
@seed_option(help="Seed of weights and data.")
@verbosity_options
def main(
    kind,
    output_path,
    overwrite,
    steps,
    size,
    widths,
    vae_path,
    save_every,
    resume_path,
    init_path,
    mix,
    camera,
    reference,
    reference_only,
    branch_lr_scale,
    focal_range,
    pool_cache,
    seed,
) -> None:
    """Train a builtin prior (or the latent prior's autoencoder) on world renders.

    \b
    Examples:
      python -m training pixel --steps 12000 -o pixel.prior
      python -m training pixel --widths 64 128 256 -o wide.prior
      python -m training vae -o vae.prior
      python -m training latent --vae vae.prior -o latent.prior
      python -m training pixel -o pixel.prior --resume pixel.prior --overwrite
      python -m training latent --resume old.prior --focal-range 0.7 1.8 \\
          --steps 18000 -o tuned.prior
      python -m training latent --init m3d/priors/builtin/weights/latent.safetensors \\
          --focal-range 0.7 4.0 --steps 4000 -o closeups.prior
      python -m training latent --resume tuned.prior -o tuned.prior \\
          --overwrite --pool-cache ~/.cache/m3d/pools
      python -m training pixel --init m3d/priors/builtin/weights/pixel.safetensors \\
          --camera --mix objects --steps 20000 -o camera.prior
      python -m training pixel --init m3d/priors/builtin/weights/pixel.safetensors \\
          --reference --reference-only --branch-lr-scale 3.3 --steps 2000 -o styled.prior
    """
    if init_path and kind == "vae":
        raise InputError("--init: only the pixel and latent recipes, not vae")
    if mix and kind != "pixel":
        raise InputError(f"--mix: only the pixel recipe, not {kind}")
    if reference_only and not (init_path and reference):
        raise InputError("--reference-only: give --init FILE and --reference with it")
    kept_by_a_run = {
        "init": init_path,
        "widths": widths,
        "mix": mix,
        "camera": camera,
        "reference": reference,
        "branch-lr-scale": branch_lr_scale is not None,
    }
    if resume_path and any(kept_by_a_run.values()):
        named = next(name for name, given in kept_by_a_run.items() if given)
        raise InputError(f"--{named}: a resumed run keeps its own; drop it or --resume")
    if (camera or reference) and kind == "vae":
        named = "camera" if camera else "reference"
        raise InputError(f"--{named}: only the pixel and latent priors are conditioned, not vae")
    if focal_range and kind != "latent":
        raise InputError(f"--focal-range: only the latent recipe has cameras to set, not {kind}")
    if pool_cache and kind == "pixel":
        raise InputError("--pool-cache: the pixel recipe renders its images at every step, no pool")
    from m3d.cli.progress import command_progress
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from training.begin import Start, new_run, pool_reporter, resumed_run
    from training.run import train

    Output.prepare(output_path, binary=True, overwrite=overwrite)  # refuse now, not at a save
    with command_progress(f"train {kind}") as progress:
        pool_progress = pool_reporter(kind)
        if resume_path:
            changes = {"steps": steps, "focal_range": focal_range, "pool_cache": pool_cache}
            run = resumed_run(kind, resume_path, pool_progress, **changes)
        else:
            start = Start(
                size=size,
                widths=widths,
                seed=seed,
                vae_path=vae_path,
                steps=steps,
                focal_range=focal_range,
                pool_cache=pool_cache,
                init_path=init_path,
                mix=mix,
                camera=camera,
                reference=reference,
                reference_only=reference_only,
                branch_lr_scale=branch_lr_scale,
            )
            run = new_run(kind, start, pool_progress)
        saved = None  # the step OUTPUT holds, once written in this session

        def save(current) -> None:
            nonlocal saved
            data = checkpoint_to_bytes(current.checkpoint())
            Output.prepare(output_path, binary=True, overwrite=True).write(data)
            saved = current.iteration
            kept_on_interrupt(
                f"saved {output_path} at step {saved}; continue it with --resume "
                f"{output_path} --overwrite"
            )

        train(run, progress, on_save=save, save_every=save_every)
        if saved != run.iteration:  # the steps since the last save, or none taken at all
            save(run)

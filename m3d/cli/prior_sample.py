"""`m3d prior sample`: what a prior believes a prompt looks like, as a row of images in a PNG."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import Output, output_options
from m3d.cli.options import Finite, seed_option
from m3d.cli.prior_option import prior_option


@click.command(context_settings=CONTEXT_SETTINGS, short_help="Sample images of a prompt to a PNG.")
@click.argument("prompt")
@prior_option
@click.option(
    "-n",
    "--n",
    "--count",
    "count",
    type=click.IntRange(1, 64),
    default=8,
    show_default=True,
    help="Samples.",
)
@seed_option()
@click.option(
    "--steps", type=click.IntRange(2, 1000), default=50, show_default=True, help="DDIM steps."
)
@click.option(
    "--guidance-scale",
    type=Finite(),
    default=None,
    help="Classifier-free guidance [default: the prior's own: builtin pixel 3, builtin latent 5, "
    "diffusers 7.5].",
)
@output_options
@verbosity_options
def sample(prompt, prior_path, count, seed, steps, guidance_scale, output_path, overwrite) -> None:
    """Sample COUNT images for PROMPT and write them side by side as a PNG (-o PATH).

    \b
    Examples:
      m3d prior sample "a red cube, front view" -o cube.png
      m3d prior sample "a mug with a red handle, side view" -n 4 -o mug.png
      m3d prior sample "a green torus with white dots, front view" --prior builtin:latent -o t.png
    """
    from m3d.errors import InputError

    if output_path in (None, "-"):
        raise InputError("m3d prior sample writes a PNG: give -o PATH.png")
    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    import torch

    from m3d.formats.images import encode_image
    from m3d.priors.load import load_prior
    from m3d.priors.sample import sample as draw

    prior_model, _ = load_prior(prior_path, "pixel")
    images = draw(
        prior_model, [prompt] * count, torch.Generator().manual_seed(seed), steps, guidance_scale
    )
    row = torch.cat(list(images.permute(0, 2, 3, 1)), 1).numpy()
    output.write(encode_image(row))

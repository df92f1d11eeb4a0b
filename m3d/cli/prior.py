"""`m3d prior`: look at a prior: `info` describes it, `sample` shows what it believes."""

import json

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import Output, output_options


def _prior_option(f):
    return click.option(
        "--prior",
        "prior_path",
        default=None,
        metavar="PRIOR",
        help="builtin:pixel (default), builtin:latent, or a prior file.",
    )(f)


@click.group(context_settings=CONTEXT_SETTINGS, short_help="Describe or sample a prior.")
def prior() -> None:
    """Describe a prior or sample images from it.

    PRIOR is builtin:pixel (the coarse stage's default, 32²), builtin:latent (the refine
    stage's, 128²), or a prior file written by `python -m m3d.priors.builtin.train`.

    \b
    Examples:
      m3d prior info
      m3d prior sample "a red cube, front view" -o cube.png
      m3d prior sample "a red cube with white stripes, side view" --prior builtin:latent -o s.png
    """


@prior.command(context_settings=CONTEXT_SETTINGS, short_help="Describe a prior file as JSON.")
@_prior_option
@verbosity_options
def info(prior_path: str) -> None:
    """Print a prior's kind, space, resolution, size and vocabulary as JSON.

    \b
    Examples:
      m3d prior info | jq .resolution
      m3d prior info --prior builtin:latent
    """
    prior_model, record, source = _load(prior_path)
    from m3d.priors.builtin.text import vocabulary

    parameters = sum(p.numel() for m in prior_model.modules().values() for p in m.parameters())
    report = {
        "prior": source,
        "kind": "builtin",
        "space": prior_model.space,
        "resolution": prior_model.image_size,
        "parameters": parameters,
        "trained_steps": record.iterations,
        "vocabulary": list(vocabulary()[1:]),
    }
    click.echo(json.dumps(report, indent=2, sort_keys=True))


@prior.command(context_settings=CONTEXT_SETTINGS, short_help="Sample images of a prompt to a PNG.")
@click.argument("prompt")
@_prior_option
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
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option(
    "--steps", type=click.IntRange(2, 1000), default=50, show_default=True, help="DDIM steps."
)
@click.option(
    "--guidance-scale", type=float, default=3.0, show_default=True, help="Classifier-free guidance."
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
    import tempfile
    from pathlib import Path

    import torch

    from m3d.formats.images import write_image
    from m3d.priors.sample import sample as draw

    prior_model, _, _ = _load(prior_path)
    images = draw(
        prior_model, [prompt] * count, torch.Generator().manual_seed(seed), steps, guidance_scale
    )
    row = torch.cat(list(images.permute(0, 2, 3, 1)), 1).numpy()
    with (
        tempfile.TemporaryDirectory() as folder
    ):  # OpenImageIO writes files; Output makes it atomic
        temporary = Path(folder) / "grid.png"
        write_image(temporary, row)
        output.write(temporary.read_bytes())


def _load(value: str | None):
    """The prior, its training record and what to call it."""
    from m3d.priors.load import load_prior, parse_prior

    prior_model, checkpoint = load_prior(value, "pixel")
    return prior_model, checkpoint.manifest.lineage[-1], parse_prior(value, "pixel").describe()

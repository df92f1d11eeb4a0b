"""`--prior PRIOR`, the option every `m3d prior` subcommand takes."""

import click

prior_option = click.option(
    "--prior",
    "prior_path",
    default=None,
    metavar="PRIOR",
    help="builtin:pixel (default), builtin:latent, a prior file, onnx:DIR or diffusers:PATH.",
)

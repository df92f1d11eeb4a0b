"""``python -m training {pixel,vae,latent}``: train a builtin prior (see training.cli)."""

from m3d.cli.common import run
from training.cli import main

run(main, prog_name="python -m training")

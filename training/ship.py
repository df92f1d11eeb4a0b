"""Turn trained prior files into the weights shipped inside the package.

    python -m training.ship pixel.prior latent.prior
    python -m training.ship --last styled.prior

Each file loses its optimizer state, the moving average of its weights (if it kept one)
replaces its last weights (with `--last`, the last weights are kept: a short run, such as a
reference encoder fitted alone for a few thousand steps, whose average still holds much of its
random start), its tensors become float16 (half the size; the priors run in
float32, and the rounding is far below what their samples can show), and it is written to
m3d/priors/builtin/weights/<space>.safetensors with its manifest and lineage, so that the
shipped weights still say which recipe, config and step produced them.
"""

from dataclasses import replace

import click
import torch

from m3d.cli.common import CONTEXT_SETTINGS, run, verbosity_options
from m3d.cli.io import Output, read_checkpoint
from m3d.formats.checkpoint import Checkpoint, checkpoint_to_bytes
from m3d.priors.builtin.model import load_builtin_prior
from m3d.priors.load import shipped_weights


def shippable(checkpoint: Checkpoint, last: bool = False) -> Checkpoint:
    """The same prior without optimizer state, with the moving average of its weights (where
    it has one, unless `last`) in place of the last weights, in float16."""
    tensors = {
        name: value
        for name, value in checkpoint.tensors.items()
        if not name.startswith(("optim.", "ema."))
    }
    if not last:
        tensors |= {
            name[len("ema.") :]: value
            for name, value in checkpoint.tensors.items()
            if name.startswith("ema.")
        }
    tensors = {name: value.to(torch.float16) for name, value in tensors.items()}
    return Checkpoint(replace(checkpoint.manifest, optimizer=None), tensors)


@click.command(context_settings=CONTEXT_SETTINGS)
@click.argument("files", nargs=-1, required=True)
@click.option("--last", is_flag=True, help="Ship the last weights, not their moving average.")
@verbosity_options
def main(files, last) -> None:
    """Write trained prior FILES into the package as its builtin priors."""
    for path in files:
        checkpoint = read_checkpoint(path, ("prior",), needed_by="ship")
        prior = load_builtin_prior(checkpoint, path)  # refuses what is not a trained prior
        target = shipped_weights(prior.space)
        data = checkpoint_to_bytes(shippable(checkpoint, last))
        Output.prepare(str(target), binary=True, overwrite=True).write(data)
        click.echo(f"{path} -> {target} ({len(data) / 2**20:.1f} MiB)", err=True)


if __name__ == "__main__":
    run(main, prog_name="python -m training.ship")

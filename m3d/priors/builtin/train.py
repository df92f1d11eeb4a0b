"""Training recipes of the builtin priors: ``python -m m3d.priors.builtin.train pixel``.

Trains on world renders drawn on the fly (m3d.priors.builtin.data), reports progress on stderr,
saves a resumable `prior` checkpoint every ``--save-every`` steps and on Ctrl-C, and resumes
from one with ``--resume`` to the same result as an uninterrupted run.

    python -m m3d.priors.builtin.train pixel --steps 12000 -o pixel.prior
    python -m m3d.priors.builtin.train pixel -o pixel.prior --resume pixel.prior --overwrite
"""

import time
from dataclasses import dataclass, replace

import click
import torch

from m3d.cli.common import CONTEXT_SETTINGS, run, verbosity_options
from m3d.cli.io import Output, read_checkpoint
from m3d.cli.progress import command_progress
from m3d.formats.checkpoint import Checkpoint, checkpoint_to_bytes
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors.builtin.data import training_batch
from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior, load_builtin_prior
from m3d.priors.protocol import denoising_loss
from m3d.stages.config import config_from_dict, config_to_dict
from m3d.stages.progress import ProgressEvent


@dataclass(frozen=True)
class TrainConfig:
    """How a builtin pixel prior is trained."""

    steps: int = 12000
    """Optimizer steps."""
    scenes: int = 8
    """Scenes per batch."""
    views: int = 4
    """Views per scene."""
    lr: float = 3e-4
    """Adam learning rate."""
    seed: int = 0
    """Seed of the initial weights and of the data stream."""


def named_parameters(prior: BuiltinPixelPrior) -> dict[str, torch.nn.Parameter]:
    return {
        f"{name}.{key}": p
        for name, module in prior.modules().items()
        for key, p in module.named_parameters()
    }


def train(
    prior: BuiltinPixelPrior,
    cfg: TrainConfig,
    start: int,
    optimizer,
    progress,
    stop_at: int | None = None,
):
    """Run steps `start`..`stop_at` (default: cfg.steps); returns the next step."""
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    for step in range(start, end):
        batch = training_batch(step, cfg.seed, prior.image_size, cfg.scenes, cfg.views)
        generator = torch.Generator().manual_seed(cfg.seed * 7_919 + step)
        loss = denoising_loss(prior, batch.images, batch.prompts, generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        progress(ProgressEvent(step=step + 1, total=cfg.steps, loss=loss.item()))
    return end


def to_checkpoint(prior, cfg: TrainConfig, optimizer, step: int, seconds: float) -> Checkpoint:
    record, optim_tensors = pack_optimizer(optimizer, named_parameters(prior))
    config = {"prior": config_to_dict(prior.config), "train": config_to_dict(cfg), "step": step}
    manifest = Manifest(
        kind="prior",
        seed=cfg.seed,
        optimizer=record,
        lineage=(StageRecord("train-pixel", config, iterations=step, seconds=seconds),),
    )
    tensors = {name: p.detach() for name, p in named_parameters(prior).items()} | optim_tensors
    return Checkpoint(manifest, tensors)


def from_checkpoint(checkpoint: Checkpoint, source: str):
    """Prior (in training mode), training config, optimizer, next step and seconds spent."""
    (record,) = checkpoint.manifest.lineage[-1:]
    prior = load_builtin_prior(checkpoint, source)
    for module in prior.modules().values():
        module.train()
    cfg = config_from_dict(TrainConfig, record.config["train"], source)
    params = named_parameters(prior)
    optimizer = torch.optim.Adam(params.values(), lr=cfg.lr)
    unpack_optimizer(optimizer, params, checkpoint.manifest.optimizer, checkpoint.tensors, source)
    return prior, cfg, optimizer, int(record.config["step"]), record.seconds


@click.command(context_settings=CONTEXT_SETTINGS)
@click.argument("kind", type=click.Choice(["pixel"]))
@click.option("-o", "--output", "output_path", required=True, help="The prior file to write.")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")
@click.option(
    "--steps", type=click.IntRange(1), default=None, help="Optimizer steps [default: 12000]."
)
@click.option(
    "--size", type=click.IntRange(8, 128), default=32, show_default=True, help="Image size."
)
@click.option(
    "--save-every",
    type=click.IntRange(1),
    default=500,
    show_default=True,
    help="Steps between saves.",
)
@click.option("--resume", "resume_path", default=None, help="Continue from this prior file.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of weights and data.")
@verbosity_options
def main(kind, output_path, overwrite, steps, size, save_every, resume_path, seed) -> None:
    """Train a builtin prior on world renders.

    \b
    Examples:
      python -m m3d.priors.builtin.train pixel --steps 12000 -o pixel.prior
      python -m m3d.priors.builtin.train pixel -o pixel.prior --resume pixel.prior --overwrite
    """
    torch.manual_seed(seed)
    Output.prepare(
        output_path, binary=True, overwrite=overwrite
    )  # refuse now, not at the first save
    if resume_path:
        checkpoint = read_checkpoint(resume_path, ("prior",), needed_by="--resume")
        prior, cfg, optimizer, start, spent = from_checkpoint(checkpoint, resume_path)
    else:
        prior, cfg, start, spent = (
            BuiltinPixelPrior(BuiltinConfig(image_size=size)),
            TrainConfig(seed=seed),
            0,
            0.0,
        )
        optimizer = torch.optim.Adam(named_parameters(prior).values(), lr=cfg.lr)
    cfg = replace(cfg, steps=steps or cfg.steps)
    began, step = time.monotonic(), start
    with command_progress(f"train {kind}") as progress:
        try:
            while step < cfg.steps:
                step = train(prior, cfg, step, optimizer, progress, stop_at=step + save_every)
                _save(output_path, prior, cfg, optimizer, step, spent + time.monotonic() - began)
        except KeyboardInterrupt:  # keep what was learned; the run resumes from here
            _save(output_path, prior, cfg, optimizer, step, spent + time.monotonic() - began)
            raise


def _save(path, prior, cfg, optimizer, step, seconds) -> None:
    """Atomically (re)write the run's own output file."""
    data = checkpoint_to_bytes(to_checkpoint(prior, cfg, optimizer, step, seconds))
    Output.prepare(path, binary=True, overwrite=True).write(data)


if __name__ == "__main__":
    run(main)

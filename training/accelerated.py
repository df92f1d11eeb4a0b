"""The campaign's runs on an accelerator: large batches, bfloat16 autocast, a time budget.

    python -m training.accelerated pixel --device cuda --minutes 3.5 -o OUT/pixel.prior
    python -m training.accelerated latent --device cuda --minutes 3 -o OUT/latent.prior

It continues the campaign's run of that name (training/campaign.toml; from the repository's
resume point where there is one, else as the plan begins it), on the device, for `--minutes`
of training, then writes the run as a training file: the same run, its steps advanced by the
steps taken here, which the CPU campaign continues (`python -m training.campaign snapshot`
reads a run's state; copy the file to the run's state first) or `python -m training.ship`
ships. The world's renderer draws on the CPU: the pixel recipe's batches come from `--workers`
processes, each drawing its own stream (seeded by the run's seed, its step and the worker), so
batches here are not the CPU run's; the latent recipe renders its pool in `--workers`
processes too, in chunks seeded the same way. training/gpu.sh runs both and the acceptance
suite in about 8 minutes on one H100.
"""

import time
from dataclasses import replace
from pathlib import Path

import click
import torch

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.common import run as run_command
from m3d.errors import InputError

RENDER_CHUNK = 64
"""Pool scenes per rendering task."""


@click.command(context_settings=CONTEXT_SETTINGS)
@click.argument("name")
@click.option("-o", "--output", "output_path", required=True, help="The training file to write.")
@click.option("--device", default="cuda", show_default=True, help="torch device to train on.")
@click.option(
    "--minutes", type=click.FloatRange(0.0), default=3.0, show_default=True, help="Training time."
)
@click.option(
    "--batch", type=click.IntRange(1), default=512, show_default=True, help="Images per step."
)
@click.option(
    "--lr-scale",
    type=click.FloatRange(0.0),
    default=2.0,
    show_default=True,
    help="The recipe's learning rate times this (larger batches take larger steps).",
)
@click.option(
    "--workers",
    type=click.IntRange(0),
    default=None,
    help="Rendering processes [default: the CPUs but one].",
)
@click.option("--max-steps", type=click.IntRange(1), default=None, help="Stop after this many.")
@click.option(
    "--pool-scenes",
    type=click.IntRange(1),
    default=None,
    help="Latent: scenes of the pool [default: the recipe's].",
)
@verbosity_options
def main(name, output_path, device, minutes, batch, lr_scale, workers, max_steps, pool_scenes):
    """Continue campaign run NAME on an accelerator for a few minutes."""
    import os

    from m3d.cli.io import Output
    from training.campaign import RunFiles, load_plan
    from training.worker import begin

    plans = load_plan()
    if name not in plans:
        raise InputError(f"no run '{name}' in the campaign: choose one of {', '.join(plans)}")
    plan = plans[name]
    if plan.kind == "vae":
        raise InputError(
            f"{name}: an autoencoder run; the accelerated recipes are pixel and latent"
        )
    Output.prepare(output_path, binary=True, overwrite=True)
    workers = max(1, (os.cpu_count() or 2) - 1) if workers is None else workers
    scratch = Path(output_path).with_suffix(".state")
    files = replace(RunFiles.of(name), folder=scratch)  # the repository's point, no CPU state
    run, origin = begin(plan, files, _pool_maker(workers, pool_scenes))
    click.echo(f"{name}: from {origin} at step {run.iteration}", err=True)
    taken = train_on(run, torch.device(device), minutes, batch, lr_scale, workers, max_steps)
    data = _checkpoint_bytes(run)
    Output.prepare(output_path, binary=True, overwrite=True).write(data)
    click.echo(
        f"{name}: {taken} steps on {device}, now at {run.iteration}; {output_path}", err=True
    )


def train_on(run, device, minutes, batch, lr_scale, workers, max_steps=None) -> int:
    """Train `run` on `device` for `minutes` (or `max_steps`); the steps taken."""
    from training.recipes import PixelRecipe
    from training.run import named_parameters

    recipe = run.recipe
    _move(run, device)
    rates = [group["lr"] for group in run.optimizer.param_groups]
    for group, rate in zip(run.optimizer.param_groups, rates, strict=True):
        group["lr"] = rate * lr_scale
    params = named_parameters(recipe)
    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if device.type == "cuda"
        else torch.autocast("cpu", enabled=False)
    )
    if isinstance(recipe, PixelRecipe):
        batches = _pixel_batches(recipe, batch, workers, run.seed, run.iteration)
    else:
        recipe.cfg = replace(recipe.cfg, batch=batch)
        batches = None
    deadline, taken = time.monotonic() + 60 * minutes, 0
    from m3d.stages.loop import generator_for

    while time.monotonic() < deadline and (max_steps is None or taken < max_steps):
        generator = generator_for(run.seed, run.iteration)
        with autocast:
            if batches is None:
                loss, _ = recipe.loss(generator)
            else:
                loss, _ = recipe.batch_loss(next(batches), generator)
        run.optimizer.zero_grad(set_to_none=True)
        loss.float().backward()
        run.optimizer.step()
        if run.ema is not None:
            with torch.no_grad():
                for key, average in run.ema.items():
                    average.lerp_(params[key].detach(), 1 - recipe.ema_decay)
        run.iteration, taken = run.iteration + 1, taken + 1
    for group, rate in zip(run.optimizer.param_groups, rates, strict=True):
        group["lr"] = rate  # the file records the recipe's own rates
    _move(run, torch.device("cpu"))
    return taken


def _move(run, device) -> None:
    """The run's modules, optimizer state and moving average onto `device`."""
    for module in run.recipe.prior.modules().values():
        module.to(device)
    for state in run.optimizer.state.values():
        for key, value in state.items():
            if torch.is_tensor(value) and key != "step":
                state[key] = value.to(device)
    if run.ema is not None:
        run.ema = {key: value.to(device) for key, value in run.ema.items()}
    if hasattr(run.recipe, "latents"):  # a latent recipe's encoded pool
        run.recipe.latents = run.recipe.latents.to(device)


def _checkpoint_bytes(run) -> bytes:
    from m3d.formats.checkpoint import checkpoint_to_bytes

    return checkpoint_to_bytes(run.checkpoint())


class _Stream(torch.utils.data.IterableDataset):
    """Pixel-recipe batches drawn by a DataLoader worker from its own seeded stream."""

    def __init__(self, recipe, batch: int, seed: int, step: int) -> None:
        self.size, self.cfg = recipe.prior.image_size, recipe.cfg
        self.references = recipe.prior.image_conditioned
        self.scenes = max(1, batch // recipe.cfg.views)
        self.seed, self.step = seed, step

    def __iter__(self):
        from training.pools import training_batch

        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else 0
        k = 0
        while True:
            g = torch.Generator().manual_seed(hash((self.seed, self.step, worker, k)) % 2**63)
            b = training_batch(
                g,
                self.size,
                self.scenes,
                self.cfg.views,
                mix=self.cfg.mix,
                references=self.references,
                shape_only=self.cfg.shape_only,
            )
            yield b
            k += 1


def _pixel_batches(recipe, batch: int, workers: int, seed: int, step: int):
    loader = torch.utils.data.DataLoader(
        _Stream(recipe, batch, seed, step),
        batch_size=None,
        num_workers=workers,
        pin_memory=torch.cuda.is_available(),
        prefetch_factor=4 if workers else None,
        persistent_workers=bool(workers),
    )
    return iter(loader)


def _pool_maker(workers: int, scenes: int | None):
    """How `begin` gets a latent run's pool: rendered in chunks by `workers` processes."""

    def make(prior, cfg, progress=None, cache=None):
        from concurrent.futures import ProcessPoolExecutor

        from training.pools import Pool

        count = scenes or cfg.scenes
        chunks = [
            (min(RENDER_CHUNK, count - start), start) for start in range(0, count, RENDER_CHUNK)
        ]
        tasks = [(prior.image_size, prior.image_conditioned, cfg, n, s) for n, s in chunks]
        if workers > 1:
            with ProcessPoolExecutor(workers) as pool:
                parts = list(pool.map(_render_chunk, tasks))
        else:
            parts = [_render_chunk(task) for task in tasks]
        references = [p.references for p in parts]
        return Pool(
            torch.cat([p.images for p in parts]),
            tuple(q for p in parts for q in p.prompts),
            torch.cat([p.cameras for p in parts]),
            torch.cat(references) if references[0] is not None else None,
        )

    return make


def _render_chunk(task):
    from m3d.render.camera_distribution import COARSE_CAMERAS
    from training.pools import PRIOR_SHADINGS, rendered_pool

    torch.set_num_threads(1)
    size, references, cfg, count, start = task
    cameras = replace(COARSE_CAMERAS, focal_range=tuple(cfg.focal_range))
    seed = cfg.seed * 1_000_003 + start + 1
    return rendered_pool(
        count, cfg.views, size, seed, PRIOR_SHADINGS, None, cameras, references=references
    )


if __name__ == "__main__":
    run_command(main, prog_name="python -m training.accelerated")

"""`m3d cameras`: the cameras and lights a stage samples, as JSON lines."""

import json

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import Output, output_options
from m3d.cli.options import seed_option
from m3d.stages.config import PRESETS


@click.command(
    context_settings=CONTEXT_SETTINGS, short_help="Show the cameras and lights a stage samples."
)
@click.option(
    "--stage",
    type=click.Choice(["coarse", "refine"]),
    default="coarse",
    show_default=True,
    help="Whose camera distribution: coarse (wide) or refine (close-ups).",
)
@click.option(
    "--preset",
    type=click.Choice(sorted(PRESETS)),
    default=None,
    help="Settings preset [default: paper on CUDA, else cpu].",
)
@click.option(
    "-n",
    "--count",
    type=click.IntRange(1, 100_000),
    default=8,
    show_default=True,
    help="How many cameras.",
)
@seed_option()
@click.option("--orbit", is_flag=True, help="A fixed orbit (distance 2) instead of random cameras.")
@click.option(
    "--resolution",
    type=click.IntRange(1, 16384),
    default=None,
    help="Image size for the MVP matrices [default: the stage's].",
)
@output_options
@verbosity_options
def cameras(
    stage: str,
    preset: str | None,
    count: int,
    seed: int,
    orbit: bool,
    resolution: int | None,
    output_path: str | None,
    overwrite: bool,
) -> None:
    """Print the cameras and point lights a stage would render, one JSON object per line.

    Each line has the camera's azimuth, elevation (degrees), distance, focal multiplier, view
    label (front, side, back, overhead: the prompt suffix it gets), position, light position, and
    its camera-to-world and model-view-projection matrices. Sampling is deterministic for a
    seed. Conventions: +Z up, the front faces +X; see docs/conventions.md.

    \b
    Examples:
      m3d cameras -n 4 --seed 1
      m3d cameras --stage refine --preset paper -n 32 -o cams.jsonl
      m3d cameras --orbit -n 8 | jq -r .view
    """
    import torch

    from m3d.cli.common import resolve_device
    from m3d.render.cameras import camera_records, orbit_cameras, sample_cameras
    from m3d.stages.config import default_preset, preset_config

    output = Output.prepare(output_path, binary=False, overwrite=overwrite)
    cfg = preset_config(preset or default_preset(resolve_device().type), stage)  # a distribution
    generator = torch.Generator().manual_seed(seed)
    batch = orbit_cameras(count) if orbit else sample_cameras(count, cfg, generator)
    records = camera_records(batch, resolution or cfg.resolution)
    output.write("".join(json.dumps(record, sort_keys=True) + "\n" for record in records))

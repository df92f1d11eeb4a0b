"""Test commands built on m3d's real CLI machinery, standing in for stages that write checkpoints.

    python tests/ckpt_tool.py write [--kind K] [-o PATH] [--overwrite] [--sleep S]
    python tests/ckpt_tool.py check --kind K [INPUT]

`write` prepares its output first, optionally "works" for S seconds (printing 'working' on stderr),
then writes, so tests can interrupt it, point it at a terminal, or make it overwrite. `check` reads
a checkpoint that must be of kind K, as a stage does, and prints its prompt.
"""

import sys
import time
from pathlib import Path

import click

sys.path.insert(0, str(Path(__file__).parent))

from builders import tiny_checkpoint  # noqa: E402

from m3d.cli.common import Settings, run, verbosity_options  # noqa: E402
from m3d.cli.io import Output, input_argument, output_options, read_checkpoint  # noqa: E402
from m3d.formats.checkpoint import checkpoint_to_bytes  # noqa: E402


@click.group()
@click.pass_context
def tool(ctx: click.Context) -> None:
    ctx.ensure_object(Settings).command = ctx.invoked_subcommand or ""


@tool.command()
@click.option("--kind", default="field")
@click.option("--seed", default=0)
@click.option("--sleep", default=0.0)
@output_options
@verbosity_options
def write(kind: str, seed: int, sleep: float, output_path: str | None, overwrite: bool) -> None:
    output = Output.prepare(output_path, binary=True, overwrite=overwrite)
    data = checkpoint_to_bytes(tiny_checkpoint(kind, seed))
    if sleep:
        click.echo("working", err=True)
        time.sleep(sleep)
    output.write(data)


@tool.command()
@click.option("--kind", required=True)
@input_argument
@verbosity_options
def check(kind: str, input_path: str | None) -> None:
    checkpoint = read_checkpoint(input_path, kinds=(kind,), needed_by="ckpt_tool check")
    click.echo(checkpoint.manifest.prompt)


if __name__ == "__main__":
    run(tool)

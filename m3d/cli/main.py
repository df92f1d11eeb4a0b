"""The `m3d` command group. Commands are plain imports: their modules import torch only when run."""

import click

from m3d import __version__
from m3d.cli.batch import batch
from m3d.cli.cameras import cameras
from m3d.cli.coarse import coarse
from m3d.cli.common import (
    CONTEXT_SETTINGS,
    Settings,
    allow_download_option,
    device_option,
    run,
    verbosity_options,
)
from m3d.cli.edit import edit
from m3d.cli.eval import eval_command
from m3d.cli.export import export
from m3d.cli.extract import extract
from m3d.cli.info import info
from m3d.cli.personalize import personalize
from m3d.cli.prior import prior
from m3d.cli.refine import refine
from m3d.cli.render import render


@click.group(context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, "--version", prog_name="m3d")
@verbosity_options
@device_option
@allow_download_option
@click.pass_context
def cli(ctx: click.Context) -> None:
    """Text to textured 3D meshes with the Magic3D method, one composable command per stage.

    Commands read a checkpoint from a path or stdin and write their result to -o PATH or
    stdout, so they chain in pipes, Makefiles and CI jobs. Logs and progress go to stderr.
    Exit codes: 0 success, 1 runtime failure, 2 bad usage or input.

    \b
    Examples:
      m3d coarse "a red cube" -o cube.field.m3d
      m3d coarse "a red cube" | m3d refine | m3d export -o cube.glb
      m3d edit cube.field.m3d --prompt "a blue cube" | m3d refine | m3d export -o blue.glb
      m3d render cube.glb -o cube.gif
      m3d info cube.field.m3d
      m3d cameras --stage refine -n 4 --seed 1
      m3d eval cube.glb --prompt "a red cube"
    """
    ctx.ensure_object(Settings).command = ctx.invoked_subcommand or ""


cli.add_command(coarse)
cli.add_command(extract)
cli.add_command(refine)
cli.add_command(edit)
cli.add_command(personalize)
cli.add_command(export)
cli.add_command(render)
cli.add_command(info)
cli.add_command(cameras)
cli.add_command(eval_command)
cli.add_command(prior)
cli.add_command(batch)


def main() -> None:
    """Console-script entry point."""
    run(cli)

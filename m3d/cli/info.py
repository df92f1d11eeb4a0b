"""`m3d info`: a checkpoint's manifest and tensors as JSON, validating it on the way."""

import json
import math

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options
from m3d.cli.io import echo_data, input_argument, read_input

LISTED = 10


@click.command(
    context_settings=CONTEXT_SETTINGS,
    short_help="Show a checkpoint's manifest and tensors as JSON.",
)
@input_argument
@click.option(
    "--tensors", "all_tensors", is_flag=True, help="List every tensor, not the first few."
)
@verbosity_options
def info(input_path: str | None, all_tensors: bool) -> None:
    """Print the manifest and tensor summary of a checkpoint as JSON on stdout.

    INPUT is a checkpoint path; '-' or nothing reads stdin. The checkpoint is fully validated:
    a damaged or foreign file fails with one line saying what is wrong (exit code 2).

    \b
    Examples:
      m3d info cube.field.m3d
      m3d info --tensors cube.field.m3d | jq '.tensors.listed[].name'
      m3d coarse "a red cube" | m3d info
    """
    from m3d.formats.checkpoint import read_manifest
    from m3d.formats.manifest import manifest_to_dict
    from m3d.stages.lineage import check_lineage

    data, source = read_input(input_path)
    manifest, entries = read_manifest(data, source)  # checks the tensors too
    check_lineage(
        manifest, source, {name: math.prod(shape) for name, (_, shape) in entries.items()}
    )
    listed = [
        {"name": name, "dtype": dtype, "shape": list(shape)}
        for name, (dtype, shape) in sorted(entries.items())
    ]
    summary = {
        "count": len(entries),
        "elements": sum(math.prod(shape) for _, shape in entries.values()),
        "listed": listed if all_tensors else listed[:LISTED],
        "omitted": 0 if all_tensors else max(0, len(listed) - LISTED),
    }
    report = {
        "source": source,
        "bytes": len(data),
        "manifest": manifest_to_dict(manifest),
        "tensors": summary,
    }
    echo_data(json.dumps(report, indent=2, sort_keys=True))

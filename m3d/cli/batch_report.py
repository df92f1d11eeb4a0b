"""`m3d batch report OUTDIR`: a batch's report rebuilt from its jobs' folders."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options


@click.command("report", context_settings=CONTEXT_SETTINGS, short_help="Rebuild the report.")
@click.argument("outdir", type=click.Path(file_okay=False, exists=True))
@verbosity_options
def report(outdir) -> None:
    """Rebuild OUTDIR/index.html and OUTDIR/results.jsonl from the jobs' folders.

    A job.json that is not a record m3d wrote (edited by hand, say) is left out of both, and
    the first is named: exit code 2, with the report of the others written.

    \b
    Examples:
      m3d batch report assets/
    """
    from pathlib import Path

    from m3d.batch.report import records, write_report
    from m3d.errors import InputError

    results, page, left_out = write_report(Path(outdir))
    found, _ = records(Path(outdir))
    click.echo(f"batch: {len(found)} jobs in {page} and {results}", err=True)
    if left_out:
        more = f" (and {len(left_out) - 1} more)" if len(left_out) > 1 else ""
        raise InputError(left_out[0] + more)

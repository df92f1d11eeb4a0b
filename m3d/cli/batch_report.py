"""`m3d batch report OUTDIR`: a batch's report rebuilt from its jobs' folders."""

import click

from m3d.cli.common import CONTEXT_SETTINGS, verbosity_options


@click.command("report", context_settings=CONTEXT_SETTINGS, short_help="Rebuild the report.")
@click.argument("outdir", type=click.Path(file_okay=False, exists=True))
@verbosity_options
def report(outdir) -> None:
    """Rebuild OUTDIR/index.html and OUTDIR/results.jsonl from the jobs' folders.

    \b
    Examples:
      m3d batch report assets/
    """
    from pathlib import Path

    from m3d.batch.report import records, write_report

    results, page = write_report(Path(outdir))
    click.echo(f"batch: {len(records(Path(outdir)))} jobs in {page} and {results}", err=True)

"""``dfd report``: the page over every dataset run (``make report``), or what the last runs did."""

from __future__ import annotations

from pathlib import Path

import click


@click.command(name="report")
@click.option("--datasets", "datasets_dir", type=click.Path(path_type=Path),
              default=Path("datasets"), show_default=True, help="Folder of descriptors.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("out/datasets"),
              show_default=True, help="Folder of the runs (one sub-folder per descriptor).")
@click.option("--last-runs", is_flag=True,
              help="Only say what the latest `dfd run` of each dataset did; write nothing.")
def report(datasets_dir: Path, out: Path, last_runs: bool) -> None:
    """Write OUT/index.html and OUT/SUMMARY.md over every dataset in DATASETS."""
    from pipeline.errors import InputError
    from pipeline.runs.report import last_runs as summary
    from pipeline.runs.report import write_report

    if not datasets_dir.is_dir():
        raise InputError(str(datasets_dir), "no such folder of dataset descriptors")
    if last_runs:
        click.echo(summary(datasets_dir, out), err=True)
        return
    index = write_report(datasets_dir, out)
    click.echo(f"report: {index} and {out / 'SUMMARY.md'}", err=True)

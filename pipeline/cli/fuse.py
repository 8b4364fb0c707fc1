"""``dfd fuse STORE... --out STORE``: fuse the depth maps of several stores of one scene
(thesis 003, CONTRACT §6)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("stores", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--method", type=click.Choice(["confidence", "dfeet"]), default="confidence",
              show_default=True,
              help="confidence: per-pixel confidence × focus; dfeet: the thesis's DFEET.")
@click.option("--overwrite", is_flag=True)
@click.option("-q", "--quiet", is_flag=True)
def fuse(stores: tuple[Path, ...], out: Path, method: str, overwrite: bool, quiet: bool) -> None:
    """Fuse the depth of several stores, each valid in its depth of field."""
    from pipeline.stages.fuse import run_fuse

    summary = run_fuse(list(stores), out, method, overwrite)
    if not quiet:
        click.echo(f"fuse: {method} of {len(stores)} stores → {summary['store']}", err=True)

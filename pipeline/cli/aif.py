"""``dfd aif STORE``: the all-in-focus image ``aif`` (seed 004)."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.options import cli_config, config_options


@click.command(name="aif")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--method", default="sr", show_default=True,
              help="sr (DWT + sparse representation) | pick (by focus index) | argmax.")
@config_options("aif.levels=2")
@click.option("-q", "--quiet", is_flag=True)
def aif(store: Path, method: str, config_file: str | None, settings: tuple[str, ...],
        quiet: bool) -> None:
    """Fuse the stack into one all-in-focus image `aif` (colour when the frames are)."""
    from pipeline.stages.aif import run_aif

    summary = run_aif(store, cli_config(config_file, settings), method, quiet=quiet)
    if not quiet:
        click.echo(f"aif: {summary['method']} on {summary['input']} → "
                   f"{'×'.join(map(str, summary['shape']))} in {summary['seconds']:.2f} s "
                   f"→ {store}", err=True)

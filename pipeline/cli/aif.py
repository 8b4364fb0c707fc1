"""``dfd aif STORE``: the all-in-focus image ``aif`` (seed 004)."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.options import cli_config, config_options


@click.command(name="aif")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--method", default=None,
              help="sr (DWT + sparse representation, default) | pick (by focus index) | "
                   "argmax; or aif.method.")
@config_options("aif.levels=2")
@click.option("-q", "--quiet", is_flag=True)
def aif(store: Path, method: str | None, config_file: str | None, settings: tuple[str, ...],
        quiet: bool) -> None:
    """Fuse the stack into one all-in-focus image `aif` (colour when the frames are)."""
    from pipeline.stages.aif import run_aif

    config = cli_config(config_file, settings, [("aif", "method", "--method", method)])
    summary = run_aif(store, config, quiet=quiet)
    if not quiet:
        click.echo(f"aif: {summary['method']} on {summary['input']} → "
                   f"{'×'.join(map(str, summary['shape']))} in {summary['seconds']:.2f} s "
                   f"→ {store}", err=True)

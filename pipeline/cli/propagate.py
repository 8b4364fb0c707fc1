"""``dfd propagate STORE``: fill pixels without depth, edge-aware, with their own confidence."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.options import cli_config, config_options


@click.command(name="propagate")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--method", default=None, help="guided (default) | matting.")
@config_options("propagation.radius=8")
@click.option("-q", "--quiet", is_flag=True)
def propagate(store: Path, method: str | None, config_file: str | None,
              settings: tuple[str, ...], quiet: bool) -> None:
    """Write depth_propagated and confidence_propagated: depth filled from confident pixels."""
    from pipeline.stages.propagate import run_propagate

    config = cli_config(config_file, settings, [("propagation", "method", "--method", method)])
    summary = run_propagate(store, config)
    if not quiet:
        click.echo(f"propagate: {summary['method']} guided by the {summary['guide']}: valid "
                   f"{summary['valid_before']:.3f} → {summary['valid_after']:.3f} in "
                   f"{summary['seconds']:.2f} s → {store}", err=True)

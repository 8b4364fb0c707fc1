"""``dfd register STORE``: align every frame to a reference frame (``registered``)."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.options import cli_config, config_options


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--model", default=None,
              help="translation | scale | similarity | affine (default scale).")
@click.option("--reference", type=int, default=None,
              help="Reference frame index (default the middle frame).")
@config_options("register.points=8000")
@click.option("-q", "--quiet", is_flag=True)
def register(store: Path, model: str | None, reference: int | None, config_file: str | None,
             settings: tuple[str, ...], quiet: bool) -> None:
    """Align every frame to a reference frame; write `registered`, cropped to the common area."""
    from pipeline.stages.register import run_register

    config = cli_config(config_file, settings, [
        ("register", "model", "--model", model),
        ("register", "reference", "--reference", reference)])
    summary = run_register(store, config, quiet=quiet)
    if not quiet:
        n, h, w = summary["shape"]
        click.echo(f"register: {n} frames → {h}×{w} (crop at {summary['crop']}) in "
                   f"{summary['seconds']:.2f} s → {store}", err=True)

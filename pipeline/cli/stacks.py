"""``dfd register`` and ``dfd aif``: the stages for real stacks (registration, all-in-focus)."""

from __future__ import annotations

from pathlib import Path

import click


def _config(config_file: str | None, settings: tuple[str, ...], section: str,
            **options: object) -> dict:
    from pipeline.cli.options import parse_set
    from pipeline.config import load_pipeline_config, merge

    config = load_pipeline_config(config_file, parse_set(settings))
    return merge(config, {section: options})


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--model", default=None,
              help="translation | scale | similarity | affine (default scale).")
@click.option("--reference", type=int, default=None,
              help="Reference frame index (default the middle frame).")
@click.option("--config", "config_file", default=None, help="Pipeline preset or TOML file.")
@click.option("--set", "settings", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override any config value, e.g. register.points=8000.")
@click.option("-q", "--quiet", is_flag=True)
def register(store: Path, model: str | None, reference: int | None, config_file: str | None,
             settings: tuple[str, ...], quiet: bool) -> None:
    """Align every frame to a reference frame; write `registered`, cropped to the common area."""
    from pipeline.stages.register import run_register

    config = _config(config_file, settings, "register", model=model, reference=reference)
    summary = run_register(store, config, quiet=quiet)
    if not quiet:
        n, h, w = summary["shape"]
        click.echo(f"register: {n} frames → {h}×{w} (crop at {summary['crop']}) in "
                   f"{summary['seconds']:.2f} s → {store}", err=True)


@click.command(name="aif")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--method", default="sr", show_default=True,
              help="sr (DWT + sparse representation) | pick (by focus index) | argmax.")
@click.option("--config", "config_file", default=None, help="Pipeline preset or TOML file.")
@click.option("--set", "settings", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override any config value, e.g. aif.levels=2.")
@click.option("-q", "--quiet", is_flag=True)
def aif(store: Path, method: str, config_file: str | None, settings: tuple[str, ...],
        quiet: bool) -> None:
    """Fuse the stack into one all-in-focus image `aif` (colour when the frames are)."""
    from pipeline.stages.aif import run_aif

    config = _config(config_file, settings, "aif")
    summary = run_aif(store, config, method, quiet=quiet)
    if not quiet:
        click.echo(f"aif: {summary['method']} on {summary['input']} → "
                   f"{'×'.join(map(str, summary['shape']))} in {summary['seconds']:.2f} s "
                   f"→ {store}", err=True)

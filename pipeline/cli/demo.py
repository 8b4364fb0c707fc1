"""``dfd demo``: the main job end to end on the embedded default scene (``make demo``)."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.options import cli_config


@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("out/demo"),
              show_default=True)
@click.option("--backend", default=None)
def demo(out: Path, backend: str | None) -> None:
    """Simulate, ingest, depth, evaluate and export the default 13-frame gradient stack."""
    from pipeline.runs.demo import run_demo

    run_demo(out, cli_config(None, (), [("depth", "backend", "--backend", backend)]))

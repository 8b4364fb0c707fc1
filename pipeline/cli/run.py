"""``dfd run DESCRIPTOR --out DIR``: reconstruct one dataset, redoing what changed (CONTRACT §8)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command(name="run")
@click.argument("descriptor", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output folder (default out/datasets/NAME, NAME the descriptor's file name).")
@click.option("--force", is_flag=True, help="Run every step, changed or not.")
@click.option("--dry-run", is_flag=True, help="Say which steps would run and why; run none.")
@click.option("--set", "settings", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a config value on top of the descriptor.")
@click.option("-v", "--verbose", is_flag=True,
              help="Show the stages' progress too (it always goes to DIR/run.log).")
@click.option("-q", "--quiet", is_flag=True)
def run(descriptor: Path, out: Path | None, force: bool, dry_run: bool,
        settings: tuple[str, ...], verbose: bool, quiet: bool) -> None:
    """Run a dataset descriptor's steps into DIR: store, PNGs, mesh, metrics.json, run.log."""
    from pipeline.runs.dataset import dry_run as plan_only
    from pipeline.runs.dataset import run_dataset
    from pipeline.runs.descriptor import load_descriptor

    desc = load_descriptor(descriptor, settings)
    out = out if out is not None else Path("out") / "datasets" / descriptor.stem
    if dry_run:
        for step, why in plan_only(desc, out):
            click.echo(f"{step:9} {'up to date' if why is None else 'would run: ' + why}")
        return
    run_dataset(desc, out, force=force, quiet=quiet, verbose=verbose)

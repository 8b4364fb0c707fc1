"""``dfd simulate --out DUMP``: a rendered acquisition dump with its ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.errors import InputError


@click.command()
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--scene", default="gradient", show_default=True,
              help="gradient | staircase | dome | waves | flat")
@click.option("--texture", default="gravel", show_default=True,
              help="A scikit-image sample name or an image file.")
@click.option("--size", default="640x480", show_default=True, help="WIDTHxHEIGHT")
@click.option("--frames", type=int, default=13, show_default=True)
@click.option("--sweep", default="image_distance", show_default=True,
              help="image_distance | stage")
@click.option("--optics", default="demo", show_default=True, help="Optics preset or TOML file.")
@click.option("--depth-range", nargs=2, type=float, default=None)
@click.option("--blur-slope", type=float, default=0.5, show_default=True,
              help="Stage sweeps: px of blur per z-unit.")
@click.option("--blur-floor", type=float, default=0.0, show_default=True)
@click.option("--z-step", type=float, default=1.0, show_default=True)
@click.option("--z-unit", default="frame", show_default=True)
@click.option("--write-blur-slope", is_flag=True,
              help="Stage sweeps: record the blur slope (a calibrated stack).")
@click.option("--read-noise", type=float, default=0.004, show_default=True,
              help="Read noise, std in full-scale units.")
@click.option("--full-well", type=float, default=30000, show_default=True,
              help="Electrons at full scale for shot noise (0: none).")
@click.option("--shift-px", type=float, default=0.0, show_default=True,
              help="Per-frame random shift, std in px.")
@click.option("--magnification-step", type=float, default=0.0, show_default=True,
              help="Relative magnification change per frame.")
@click.option("--dtype", default="uint16", show_default=True)
@click.option("--color", is_flag=True, help="Render RGB frames.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--mosaic", type=int, default=1, show_default=True,
              help="Render N times smaller and mirror-tile N×N (large test stacks).")
@click.option("--overwrite", is_flag=True)
@click.option("-q", "--quiet", is_flag=True)
def simulate(out: Path, size: str, depth_range: tuple[float, float] | None, overwrite: bool,
             quiet: bool, **kw: Any) -> None:
    """Render a synthetic acquisition dump with ground_truth_depth.npy beside it."""
    from pipeline.simulate.focus_stack import SimulationSpec
    from pipeline.simulate.focus_stack import simulate as run

    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise InputError("--size", f"expected WIDTHxHEIGHT, got {size!r}") from None
    spec = SimulationSpec(width=width, height=height, depth_range=depth_range, **kw)
    run(spec, out, overwrite=overwrite, quiet=quiet)
    if not quiet:
        click.echo(f"simulate: wrote {out}", err=True)

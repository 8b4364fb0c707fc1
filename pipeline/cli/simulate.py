"""``dfd simulate --out DUMP``: a rendered acquisition dump with its ground truth.

``--kind stack`` (the default) renders a focus sweep (:mod:`pipeline.simulate.focus_stack`);
``--kind single`` one photograph of a layered scene with ``ground_truth_blur.npy`` and
``ground_truth_depth.npy`` (:mod:`pipeline.simulate.single_image`, CONTRACT §4).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.errors import InputError

SINGLE_ONLY = ("planes", "sigma_max", "focus_side", "soft_edge", "blurry_texture", "slanted")


@click.command()
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--kind", type=click.Choice(["stack", "single"]), default="stack",
              show_default=True, help="A focus stack, or one photograph (seed 001).")
@click.option("--planes", type=int, default=4, show_default=True,
              help="single: planes of the layered scene, backdrop included.")
@click.option("--sigma-max", type=float, default=4.0, show_default=True,
              help="single: the blurriest plane's σ (px); one plane is in focus.")
@click.option("--focus-side", default="far", show_default=True,
              help="single: far | near | unknown (no focus_side in the manifest).")
@click.option("--soft-edge", type=float, default=0.0, show_default=True,
              help="single: feather the planes' outlines by this σ (px).")
@click.option("--blurry-texture", type=float, default=0.0, show_default=True,
              help="single: blur the in-focus plane's texture by this σ (px): the ambiguity.")
@click.option("--slanted", is_flag=True, help="single: a slanted backdrop.")
@click.option("--scene", default="gradient", show_default=True,
              help="gradient | staircase | dome | waves | flat")
@click.option("--texture", default="gravel", show_default=True,
              help="A scikit-image sample name or an image file (single: a comma-separated "
                   "list, one per plane).")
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
def simulate(out: Path, kind: str, size: str, depth_range: tuple[float, float] | None,
             overwrite: bool, quiet: bool, **kw: Any) -> None:
    """Render a synthetic acquisition dump with ground_truth_depth.npy beside it."""
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise InputError("--size", f"expected WIDTHxHEIGHT, got {size!r}") from None
    single = {k: kw.pop(k) for k in SINGLE_ONLY}
    if kind == "single":
        from pipeline.simulate.single_image import SingleImageSpec, simulate_single

        spec = SingleImageSpec(texture=kw["texture"], width=width, height=height,
                               read_noise=kw["read_noise"], full_well=kw["full_well"],
                               dtype=kw["dtype"], seed=kw["seed"], **single)
        simulate_single(spec, out, overwrite=overwrite)
    else:
        from pipeline.simulate.focus_stack import SimulationSpec
        from pipeline.simulate.focus_stack import simulate as run

        spec = SimulationSpec(width=width, height=height, depth_range=depth_range, **kw)
        run(spec, out, overwrite=overwrite, quiet=quiet)
    if not quiet:
        click.echo(f"simulate: wrote {out}", err=True)

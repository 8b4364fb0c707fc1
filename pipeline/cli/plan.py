"""``dfd plan``: the fewest focus settings whose depths of field cover a depth range
(thesis 003, Eq. 23-25 and 33; CONTRACT §6), and the DFD sweep for the same range (seed 000,
§3-4)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from contextlib import contextmanager

import click

from pipeline.errors import InputError


def _distance(value: str, option: str) -> float:
    try:
        out = float(value)
    except ValueError:
        raise InputError(option, f"expected a distance in mm or 'inf', got {value!r}") from None
    if math.isnan(out) or out <= 0:
        raise InputError(option, f"must be a positive distance in mm, got {value!r}")
    return out


# The physics names its fields; the user typed options.
_OPTIONS = {"near_mm": "--near", "far_mm": "--far", "coc_px": "--coc-px", "coc_um": "--coc-um",
            "coc": "--coc-px/--coc-um", "overlap": "--overlap", "optics.f_number": "--f-number"}


@contextmanager
def _as_options() -> Iterator[None]:
    try:
        yield
    except InputError as e:
        option = _OPTIONS.get(e.where)
        if option is None:
            raise
        raise InputError(f"{option} ({e.where})", e.message) from None


@click.command()
@click.option("--near", required=True, help="Nearest depth to cover (mm).")
@click.option("--far", required=True, help="Farthest depth to cover (mm, or inf).")
@click.option("--optics", default="demo", show_default=True,
              help="Optics preset or TOML file ([optics] as in configs/optics).")
@click.option("--coc-px", type=float, default=None,
              help="Acceptable circle of confusion, px on the sensor [default: 2].")
@click.option("--coc-um", type=float, default=None,
              help="Acceptable circle of confusion, µm on the sensor.")
@click.option("--overlap", type=float, default=0.0, show_default=True,
              help="Fraction of each depth of field the next one overlaps.")
@click.option("--f-number", type=float, default=None,
              help="Stop the lens to F/N instead of the preset's aperture.")
@click.option("-q", "--quiet", is_flag=True)
def plan(near: str, far: str, optics: str, coc_px: float | None, coc_um: float | None,
         overlap: float, f_number: float | None, quiet: bool) -> None:
    """Print the focus settings (JSON, CONTRACT §6) and the DFD sweep for a depth range."""
    from kernels.optics import (
        ThinLens,
        circle_of_confusion_mm,
        lens_with_f_number,
        plan_dfd_sweeps,
        plan_focus_settings,
    )
    from pipeline.config import load_optics_preset
    from pipeline.errors import optics_errors

    lo, hi = _distance(near, "--near"), _distance(far, "--far")
    if not lo < hi:
        raise InputError("--near/--far", f"near ({lo} mm) must be less than far ({hi} mm)")
    o = load_optics_preset(optics).get("optics", {})
    with _as_options(), optics_errors():
        try:
            lens = ThinLens(o["focal_length_mm"], o["lens_radius_mm"], o["rho_px_per_mm"])
        except KeyError as e:
            raise InputError(f"{optics}: optics.{e.args[0]}", "missing") from None
        if f_number is not None:
            lens = lens_with_f_number(lens, f_number)
        coc = circle_of_confusion_mm(2.0 if coc_px is None and coc_um is None else coc_px,
                                     coc_um, o.get("pixel_size_mm"))
        focus = plan_focus_settings(lens, lo, hi, coc, overlap)
        # beyond where 1/D vanishes beside 1/F in floating point, far is infinity: no sweep
        # ends there (as for --far inf)
        at_infinity = 1.0 / lens.focal_length_mm - 1.0 / hi == 1.0 / lens.focal_length_mm
        sweeps = plan_dfd_sweeps(lens, (lo, hi)) if not at_infinity else ()
    out = focus.as_dict()
    out["dfd_sweeps"] = [s.as_dict() for s in sweeps]
    click.echo(json.dumps(out))
    if not quiet:
        click.echo(f"plan: {len(focus.settings)} focus settings cover "
                   f"{focus.covers_mm[0]:.4g}-{focus.covers_mm[1]:.4g} mm at a "
                   f"{coc * 1000:.3g} µm circle of confusion", err=True)
        for s in sweeps:
            click.echo(f"plan: DFD sweep over {s.depth_range_mm[0]:.4g}-"
                       f"{s.depth_range_mm[1]:.4g} mm: {s.frames} frames, step "
                       f"{s.step_mm:.4g} mm, K = {s.k} (blur difference "
                       f"{s.blur_difference_px:.1f} px"
                       + ("" if s.enough_blur_difference else ", too small for this aperture")
                       + ")", err=True)

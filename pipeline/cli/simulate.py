"""``dfd simulate --out DUMP``: a rendered acquisition dump with its ground truth.

``--kind stack`` (the default) renders a focus sweep (:mod:`pipeline.simulate.focus_stack`);
``--kind single`` one photograph of a layered scene with ``ground_truth_blur.npy`` and
``ground_truth_depth.npy`` (:mod:`pipeline.simulate.single_image`, CONTRACT §4); ``--kind
views`` three views of a deep scene for several focus groups, with ``ground_truth_depth.npy``
and ``ground_truth_disparity.npy`` (:mod:`pipeline.simulate.views`, CONTRACT §6);
``--kind structured-light`` phase-shifted stripes with flat, dark and calibration frames
(:mod:`pipeline.simulate.structured_light`, CONTRACT §5).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.errors import InputError

SINGLE_ONLY = ("planes", "sigma_max", "focus_side", "soft_edge", "blurry_texture", "slanted")
STRUCTURED_ONLY = ("phases", "period", "duty", "orientation", "projector_focus", "aperture",
                   "psf", "camera_focus", "calibration_depths", "no_flat", "no_dark")
MAX_PIXELS = 1 << 28  # per rendered image: 16384², beyond what fits a frame stack in memory
VIEWS_ONLY = ("baseline", "coc_px", "focus_mm", "zero_disparity")


@click.command()
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--kind", type=click.Choice(["stack", "single", "views", "structured-light"]),
              default="stack", show_default=True,
              help="A focus stack, one photograph (seed 001), three views per focus group "
                   "(seed 003), or projected stripes (seed 002).")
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
@click.option("--baseline", type=float, default=None,
              help="views: mm between neighbouring views [default: the preset's].")
@click.option("--coc-px", type=float, default=4.0, show_default=True,
              help="views: circle of confusion the focus groups are planned for (px).")
@click.option("--focus", "focus_mm", type=float, multiple=True,
              help="views: focus distance of a group (mm; repeat; default: planned).")
@click.option("--zero-disparity", type=float, default=0.0, show_default=True,
              help="views: disparity (px) that the side views are shifted to cancel.")
@click.option("--scene", default=None,
              help="stack: gradient (default) | staircase | dome | waves | flat; "
                   "structured-light: staircase (default) | plane | tilted | dome | waves")
@click.option("--phases", type=int, default=4, show_default=True,
              help="structured-light: frames, at equally spaced stripe phases.")
@click.option("--period", type=float, default=16.0, show_default=True,
              help="structured-light: stripe period (px).")
@click.option("--duty", type=float, default=0.5, show_default=True,
              help="structured-light: lit share of a period.")
@click.option("--orientation", default="vertical", show_default=True,
              help="structured-light: vertical | horizontal stripes.")
@click.option("--projector-focus", type=float, default=380.0, show_default=True,
              help="structured-light: the projector's focus distance (mm).")
@click.option("--aperture", type=float, default=4.4, show_default=True,
              help="structured-light: the projector's aperture radius (mm).")
@click.option("--psf", default="gaussian", show_default=True,
              help="structured-light: the projector's PSF, gaussian | pillbox.")
@click.option("--camera-focus", type=float, default=None,
              help="structured-light: focus the camera here (mm); default: sharp everywhere.")
@click.option("--calibration-depths", type=int, default=7, show_default=True,
              help="structured-light: flat-target frames across the range ±5 mm.")
@click.option("--no-flat", is_flag=True, help="structured-light: no flat frame.")
@click.option("--no-dark", is_flag=True, help="structured-light: no dark frame.")
@click.option("--texture", default="gravel", show_default=True,
              help="A scikit-image sample name or an image file (single: a comma-separated "
                   "list, one per plane; views: for wall, floor and objects, default a set "
                   "of five).")
@click.option("--size", default="640x480", show_default=True, help="WIDTHxHEIGHT")
@click.option("--frames", type=int, default=13, show_default=True)
@click.option("--sweep", default="image_distance", show_default=True,
              help="image_distance | stage")
@click.option("--optics", default=None,
              help="Optics preset or TOML file [default: demo; views: deep-scene].")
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
             optics: str | None, overwrite: bool, quiet: bool, **kw: Any) -> None:
    """Render a synthetic acquisition dump with ground_truth_depth.npy beside it."""
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise InputError("--size", f"expected WIDTHxHEIGHT, got {size!r}") from None
    if width * height > MAX_PIXELS * max(1, kw["mosaic"]) ** 2:
        raise InputError("--size", f"{width}x{height} is more than {MAX_PIXELS:,} pixels to "
                                   "render (--mosaic N renders N² times fewer)")
    if kw["seed"] < 0:
        raise InputError("--seed", f"must be >= 0, got {kw['seed']}")
    single = {k: kw.pop(k) for k in SINGLE_ONLY}
    structured = {k: kw.pop(k) for k in STRUCTURED_ONLY}
    scene = kw.pop("scene")
    views = {k: kw.pop(k) for k in VIEWS_ONLY}
    if kind == "structured-light":
        from pipeline.simulate.structured_light import StructuredLightSpec, simulate_structured

        spec = StructuredLightSpec(
            scene=scene or "staircase", texture=kw["texture"], width=width, height=height,
            phases=structured["phases"], period_px=structured["period"],
            duty=structured["duty"], orientation=structured["orientation"],
            depth_range=tuple(depth_range) if depth_range else (395.0, 445.0),
            projector_focus_mm=structured["projector_focus"],
            aperture_radius_mm=structured["aperture"], psf=structured["psf"],
            camera_focus_mm=structured["camera_focus"],
            calibration_depths=structured["calibration_depths"],
            flat=not structured["no_flat"], dark=not structured["no_dark"],
            read_noise=kw["read_noise"], full_well=kw["full_well"], dtype=kw["dtype"],
            seed=kw["seed"])
        simulate_structured(spec, out, overwrite=overwrite)
    elif kind == "views":
        from pipeline.simulate.views import ViewsSpec, simulate_views

        textures = tuple(t for t in kw["texture"].split(",") if t)
        spec = ViewsSpec(
            width=width, height=height, optics=optics or "deep-scene", depth_range=depth_range,
            baseline_mm=views["baseline"], coc_px=views["coc_px"],
            focus_mm=views["focus_mm"], zero_disparity_px=views["zero_disparity"],
            textures=textures if kw["texture"] != "gravel" else ViewsSpec.textures,
            read_noise=kw["read_noise"], full_well=kw["full_well"], seed=kw["seed"])
        simulate_views(spec, out, overwrite=overwrite, quiet=quiet)
    elif kind == "single":
        from pipeline.simulate.single_image import SingleImageSpec, simulate_single

        spec = SingleImageSpec(texture=kw["texture"], width=width, height=height,
                               read_noise=kw["read_noise"], full_well=kw["full_well"],
                               dtype=kw["dtype"], seed=kw["seed"], **single)
        simulate_single(spec, out, overwrite=overwrite)
    else:
        from pipeline.simulate.focus_stack import SimulationSpec
        from pipeline.simulate.focus_stack import simulate as run

        spec = SimulationSpec(width=width, height=height, depth_range=depth_range,
                              scene=scene or "gradient", optics=optics or "demo", **kw)
        run(spec, out, overwrite=overwrite, quiet=quiet)
    if not quiet:
        click.echo(f"simulate: wrote {out}", err=True)

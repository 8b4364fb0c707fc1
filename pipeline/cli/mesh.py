"""``dfd mesh STORE --out FILE``: the surface of a store's depth map (see pipeline/mesh.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from pipeline.cli.options import cli_config, config_options


@click.command(name="mesh")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True,
              help="Mesh .ply | .obj (+ .mtl, _texture.png) | .stl; points .ply | .pcd.")
@click.option("--mode", default=None,
              help="delaunay (default) | grid | ball-pivot | poisson.")
@click.option("--points", is_flag=True, default=None,
              help="Write the filtered point cloud instead of a mesh (implied by .pcd).")
@click.option("--max-triangles", type=int, default=None,
              help="Down-sample so the mesh has at most about this many (0: full resolution).")
@click.option("--step", type=int, default=None, help="Grid down-sampling step (overrides).")
@click.option("--voxel", type=float, default=None,
              help="Voxel down-sampling instead, voxel size in mesh units (not for grid).")
@click.option("--min-confidence", type=float, default=None,
              help="Drop depth estimates below this confidence.")
@click.option("--outliers/--no-outliers", default=None,
              help="The double-pass outlier filter (on by default).")
@click.option("--smooth", default=None, help="none | median | gaussian (height grid).")
@click.option("--smooth-size", type=int, default=None, help="Median window (odd, px).")
@click.option("--smooth-sigma", type=float, default=None, help="Gaussian sigma (px).")
@click.option("--max-slope", "max_slope_deg", type=float, default=None,
              help="Remove faces steeper than this, degrees from the view axis (0: off).")
@click.option("--max-jump", type=float, default=None,
              help="Remove faces with an edge rising more than this (mesh units; 0: off).")
@click.option("--lateral-scale", type=float, default=None,
              help="mm per pixel on the object (default: pixel_size_mm / magnification).")
@click.option("--z-scale", type=float, default=None,
              help="mm per depth unit (stage sweeps in frames or other units).")
@click.option("--z-sign", type=click.Choice(["1", "-1"]), default=None,
              help="Stage sweeps: -1 when higher points focus at smaller z.")
@click.option("--preview", type=click.Path(path_type=Path), default=None,
              help="Also render a shaded, textured view to this PNG.")
@click.option("--z-exaggeration", default=None,
              help="Preview heights ×X, or 'auto' (default; the file keeps true scale).")
@config_options("mesh.poisson_depth=10")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary to stdout.")
@click.option("-q", "--quiet", is_flag=True)
def mesh(store: Path, out: Path, preview: Path | None, config_file: str | None,
         settings: tuple[str, ...], as_json: bool, quiet: bool, z_sign: str | None,
         **options: Any) -> None:
    """Build a textured surface from a store's depth map (PLY, OBJ, STL; points PLY, PCD)."""
    from pipeline.surface.mesh import run_mesh

    options["z_sign"] = int(z_sign) if z_sign is not None else None
    flags = {"max_slope_deg": "--max-slope"}
    config = cli_config(config_file, settings, [
        ("mesh", key, flags.get(key, "--" + key.replace("_", "-")), value)
        for key, value in options.items()])
    summary = run_mesh(store, out, config.mesh, preview=preview, quiet=quiet)
    if not quiet:
        what = (f"{summary['vertices']:,} points" if summary["kind"] == "points" else
                f"{summary['vertices']:,} vertices, {summary['faces']:,} triangles "
                f"({summary['mode']})")
        click.echo(f"mesh: {what}, grid step {summary['step']}, {summary['units']}, "
                   f"texture: {summary['texture']}, {summary['seconds']:.2f} s", err=True)
        for f in summary["files"]:
            click.echo(f"mesh: wrote {f}", err=True)
        if preview is not None:
            click.echo(f"mesh: preview {preview} (heights ×{summary['z_exaggeration']:g})",
                       err=True)
    if as_json:
        click.echo(json.dumps({k: v for k, v in summary.items() if k != "options"}))

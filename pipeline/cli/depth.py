"""``dfd depth STORE``: depth and confidence by one of the methods (CONTRACT §3)."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.options import cli_config, config_options


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--method", default=None,
              help="geometric | dff | mrf | defocus-map | stereo | structured-light (default: "
                   "geometric if calibrated, dff if not, defocus-map for a single image, "
                   "stereo for views, structured-light for projected stripes).")
@click.option("--frame", default=None,
              help="defocus-map on a stack: a frame index, or all.")
@click.option("--k", "k", type=int, default=None, help="K-pair step (default round(0.35 N)).")
@click.option("--backend", default=None, help="numpy | taichi | opencl (or DFD_BACKEND).")
@click.option("--depth-range", nargs=2, type=float, default=None,
              help="Working range MIN MAX (overrides the manifest).")
@click.option("--blur-slope", type=float, default=None,
              help="Stage sweeps: px of blur per z-unit.")
@click.option("--disparity-range", nargs=2, type=int, default=None,
              help="Stereo: disparity labels MIN MAX (px; overrides the manifest).")
@click.option("--threads", type=int, default=None, help="CPU threads per kernel call.")
@click.option("--device", default=None,
              help="Backend device: taichi cpu|cuda|vulkan; opencl cpu|gpu|P:D|name.")
@click.option("--scheduler", default=None, help="sync | threads | processes | distributed.")
@click.option("--workers", type=int, default=None, help="Workers of the scheduler.")
@click.option("--local-cluster", type=int, default=None,
              help="Run on a distributed LocalCluster of N worker processes.")
@click.option("--address", default=None, help="Connect to a Dask scheduler (tcp://HOST:PORT).")
@click.option("--scheduler-file", default=None, help="Connect via a Dask scheduler file.")
@click.option("--resume", is_flag=True, help="Finish an interrupted run.")
@click.option("--mrf-optimizer", type=click.Choice(["icm", "sa"]), default=None,
              help="MRF: icm (fast) or sa (simulated annealing).")
@click.option("--lambda", "smoothness", type=float, default=None,
              help="MRF: prior weight λ (nats per (% of the working range)² of depth "
                   "difference).")
@click.option("--levels", type=int, default=None, help="MRF: number of depth labels.")
@click.option("--iterations", type=int, default=None,
              help="MRF: sweeps per pyramid level (ICM at most; SA annealing).")
@config_options("geometric.window_radius=4")
@click.option("-q", "--quiet", is_flag=True)
def depth(store: Path, method: str | None, frame: str | None, k: int | None,
          backend: str | None,
          config_file: str | None, depth_range: tuple[float, float] | None,
          blur_slope: float | None, disparity_range: tuple[int, int] | None,
          threads: int | None, device: str | None,
          scheduler: str | None, workers: int | None, local_cluster: int | None,
          address: str | None, scheduler_file: str | None, resume: bool,
          mrf_optimizer: str | None, smoothness: float | None, levels: int | None,
          iterations: int | None,
          settings: tuple[str, ...], quiet: bool) -> None:
    """Compute depth and confidence for a store."""
    from pipeline.stages.depth import run_depth

    config = cli_config(config_file, settings, [
        ("depth", "method", "--method", method), ("depth", "k", "--k", k),
        ("defocus_map", "frame", "--frame",
         int(frame) if frame is not None and frame.isascii() and frame.isdigit() else frame),
        ("depth", "backend", "--backend", backend),
        ("depth", "depth_range", "--depth-range", depth_range),
        ("depth", "blur_slope", "--blur-slope", blur_slope),
        ("stereo", "disparity_range", "--disparity-range", disparity_range),
        ("depth", "threads", "--threads", threads), ("depth", "device", "--device", device),
        ("schedule", "scheduler", "--scheduler", scheduler),
        ("schedule", "workers", "--workers", workers),
        ("schedule", "local_cluster", "--local-cluster", local_cluster),
        ("schedule", "address", "--address", address),
        ("schedule", "scheduler_file", "--scheduler-file", scheduler_file),
        ("mrf", "optimizer", "--mrf-optimizer", mrf_optimizer),
        ("mrf", "lambda", "--lambda", smoothness), ("mrf", "levels", "--levels", levels),
        ("mrf", "iterations", "--iterations", iterations)])
    summary = run_depth(store, config, resume=resume, quiet=quiet)
    if not quiet:
        click.echo(f"depth: {summary['method']} on {summary['tiles']} tiles in "
                   f"{summary['seconds']:.2f} s → {store}", err=True)

"""The ``dfd`` command line (CONTRACT.md §3).

Exit codes: 0 success; 2 bad input or usage, with one line on stderr naming the file or field;
1 an internal error. Progress goes to stderr, machine-readable output to stdout.
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from pathlib import Path
from typing import Any

import click

from kernels.runtime import BackendUnavailable
from pipeline.errors import InputError


def _parse_set(values: tuple[str, ...]) -> dict[str, Any]:
    """``--set geometric.window_radius=4`` → ``{"geometric": {"window_radius": 4}}``."""
    import tomllib

    out: dict[str, Any] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise InputError("--set", f"expected SECTION.KEY=VALUE, got {item!r}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def backend_name(cli_value: str | None, config: dict[str, Any]) -> str:
    """The one place a backend name is chosen: ``--backend``, then ``DFD_BACKEND``, then config.

    ``auto`` is resolved by the depth stage to the backend that starts, so stores record what
    ran.
    """
    return cli_value or os.environ.get("DFD_BACKEND") or config["depth"].get("backend", "auto")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="dfd")
def cli() -> None:
    """Depth from defocus: focus stacks to depth maps and surfaces."""


@cli.command()
@click.argument("dump", type=click.Path(path_type=Path))
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--overwrite", is_flag=True, help="Replace an existing store.")
@click.option("--tile", default=512, show_default=True, help="y/x chunk size of the store.")
@click.option("--watch", is_flag=True,
              help="Follow an acquisition in progress until the manifest's frames are all in.")
@click.option("--settle", type=float, default=1.0, show_default=True,
              help="--watch: seconds a file's size must stay unchanged to count as arrived.")
@click.option("--timeout", type=float, default=None,
              help="--watch: give up after this many seconds without a new frame.")
@click.option("-q", "--quiet", is_flag=True)
def ingest(dump: Path, store: Path, overwrite: bool, tile: int, watch: bool, settle: float,
           timeout: float | None, quiet: bool) -> None:
    """Write an acquisition dump (folder or multi-page TIFF) into a zarr store."""
    from pipeline.ingest import ingest as run
    from pipeline.ingest import ingest_watch

    if watch:
        ingest_watch(dump, store, overwrite=overwrite, tile=tile, settle=settle,
                     timeout=timeout, quiet=quiet)
    else:
        run(dump, store, overwrite=overwrite, tile=tile, quiet=quiet)
    if not quiet:
        click.echo(f"ingest: wrote {store}", err=True)


@cli.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--method", default=None,
              help="geometric | dff | mrf (default: geometric if calibrated, else dff).")
@click.option("--k", "k", type=int, default=None, help="K-pair step (default round(0.35 N)).")
@click.option("--backend", default=None, help="numpy | taichi | opencl (or DFD_BACKEND).")
@click.option("--config", "config_file", default=None, help="Pipeline preset or TOML file.")
@click.option("--depth-range", nargs=2, type=float, default=None,
              help="Working range MIN MAX (overrides the manifest).")
@click.option("--blur-slope", type=float, default=None,
              help="Stage sweeps: px of blur per z-unit.")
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
              help="MRF: prior weight λ (nats per px² of Δσ difference).")
@click.option("--levels", type=int, default=None, help="MRF: number of Δσ labels.")
@click.option("--iterations", type=int, default=None,
              help="MRF: sweeps per pyramid level (ICM at most; SA annealing).")
@click.option("--set", "settings", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override any config value, e.g. geometric.window_radius=4.")
@click.option("-q", "--quiet", is_flag=True)
def depth(store: Path, method: str | None, k: int | None, backend: str | None,
          config_file: str | None, depth_range: tuple[float, float] | None,
          blur_slope: float | None, threads: int | None, device: str | None,
          scheduler: str | None, workers: int | None, local_cluster: int | None,
          address: str | None, scheduler_file: str | None, resume: bool,
          mrf_optimizer: str | None, smoothness: float | None, levels: int | None,
          iterations: int | None,
          settings: tuple[str, ...], quiet: bool) -> None:
    """Compute depth and confidence for a store."""
    from pipeline.config import load_pipeline_config, merge
    from pipeline.depth import run_depth

    config = load_pipeline_config(config_file, _parse_set(settings))
    config = merge(config, {
        "depth": {"method": method, "k": k,
                  "depth_range": list(depth_range) if depth_range else None,
                  "blur_slope": blur_slope, "threads": threads, "device": device},
        "schedule": {"scheduler": scheduler, "workers": workers,
                     "local_cluster": local_cluster, "address": address,
                     "scheduler_file": scheduler_file},
        "mrf": {"optimizer": mrf_optimizer, "lambda": smoothness, "levels": levels,
                "iterations": iterations}})
    config["depth"]["backend"] = backend_name(backend, config)
    summary = run_depth(store, config, resume=resume, quiet=quiet)
    if not quiet:
        click.echo(f"depth: {summary['method']} on {summary['tiles']} tiles in "
                   f"{summary['seconds']:.2f} s → {store}", err=True)


@cli.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--array", "name", default="depth", show_default=True)
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--index", type=int, default=None, help="Plane of a 3-D array (e.g. a pair).")
def export(store: Path, name: str, out: Path, index: int | None) -> None:
    """Write one array to .npy, .tif or .png (depth PNGs get a colour map and legend)."""
    import numpy as np

    from pipeline.export import write_array
    from pipeline.store import dfd_attrs, open_store, require_array

    group = open_store(store)
    arr = require_array(group, name)
    data = np.asarray(arr[...] if index is None else _plane(arr, index, name))
    leaf = name.split("/")[-1]
    depth_like = leaf in ("depth", "delta_sigma", "aif_index")
    unit = dfd_attrs(group).get("depth_unit") if leaf == "depth" else (
        "px" if leaf == "delta_sigma" else None)
    cmap = "turbo" if depth_like else ("magma" if leaf == "confidence" else None)
    write_array(data, out, leaf, unit, cmap)
    click.echo(f"export: {name} → {out}", err=True)


def _plane(arr: Any, index: int, name: str) -> Any:
    if arr.ndim != 3:
        raise InputError("--index", f"{name} is {arr.ndim}-D; --index needs a 3-D array")
    if not 0 <= index < arr.shape[0]:
        raise InputError("--index", f"must be in [0, {arr.shape[0] - 1}]")
    return arr[index]


@cli.command()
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
    from pipeline.simulate import SimulationSpec
    from pipeline.simulate import simulate as run

    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise InputError("--size", f"expected WIDTHxHEIGHT, got {size!r}") from None
    spec = SimulationSpec(width=width, height=height, depth_range=depth_range, **kw)
    run(spec, out, overwrite=overwrite, quiet=quiet)
    if not quiet:
        click.echo(f"simulate: wrote {out}", err=True)


@cli.command(name="eval")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--gt", type=click.Path(path_type=Path), required=True,
              help="Ground-truth depth (.npy).")
@click.option("--array", "name", default="depth", show_default=True)
@click.option("--plot", type=click.Path(path_type=Path), default=None,
              help="Write the Fig. 7 column plot to this PNG.")
def evaluate(store: Path, gt: Path, name: str, plot: Path | None) -> None:
    """Print RMS (Eq. 39), MAE and valid fraction as JSON."""
    import numpy as np

    from pipeline.evaluate import depth_metrics, load_ground_truth, plot_column_profile
    from pipeline.store import dfd_attrs, open_store, require_array

    group = open_store(store)
    arr = require_array(group, name)
    estimate = np.asarray(arr[...], dtype=np.float64)
    truth = load_ground_truth(gt, estimate.shape, arr.attrs.get("dfd", {}).get("crop"))
    metrics = depth_metrics(estimate, truth)
    metrics["unit"] = dfd_attrs(group).get("depth_unit")
    if plot is not None:
        plot_column_profile(estimate, truth, metrics["unit"], plot)
    click.echo(json.dumps(metrics))


@cli.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("out/demo"),
              show_default=True)
@click.option("--backend", default=None)
def demo(out: Path, backend: str | None) -> None:
    """Simulate, ingest, depth, evaluate and export the default 13-frame gradient stack."""
    from pipeline.demo import run_demo

    run_demo(out, backend)


from pipeline.cli_bench import backends as _backends_command  # noqa: E402
from pipeline.cli_bench import bench as _bench_command  # noqa: E402
from pipeline.cli_mesh import mesh as _mesh_command  # noqa: E402

cli.add_command(_mesh_command)
cli.add_command(_backends_command, name="backends")
cli.add_command(_bench_command, name="bench")

from pipeline.cli_stacks import aif, register  # noqa: E402

cli.add_command(register)
cli.add_command(aif)


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps errors to the contract's exit codes."""
    try:
        cli.main(args=argv, prog_name="dfd", standalone_mode=False)
        return 0
    except InputError as e:
        print(f"dfd: error: {e.where}: {e.message}", file=sys.stderr)
        return 2
    except BackendUnavailable as e:
        print(f"dfd: error: --backend: {e}", file=sys.stderr)
        return 2
    except click.exceptions.ClickException as e:
        print(f"dfd: error: {e.format_message().splitlines()[0]}", file=sys.stderr)
        return 2
    except click.exceptions.Abort:
        print("dfd: interrupted", file=sys.stderr)
        return 130
    except click.exceptions.Exit as e:
        return int(e.exit_code)
    except Exception:
        print("dfd: internal error (please report):", file=sys.stderr)
        traceback.print_exc()
        return 1


if __name__ == "__main__":
    sys.exit(main())

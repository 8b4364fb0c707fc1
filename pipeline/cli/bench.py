"""``dfd backends`` and ``dfd bench``: what can run here, and how fast (pipeline/bench.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from pipeline.errors import InputError


def _devices(name: str) -> list[dict[str, Any]] | str:
    """The devices a backend could select, or why they cannot be listed."""
    from kernels.runtime import BackendUnavailable

    module = {"taichi": "kernels.geometric.taichi", "opencl": "kernels.geometric.opencl"}.get(name)
    if module is None:
        return [{"select": "cpu", "available": True}]
    try:
        import importlib

        return importlib.import_module(module).devices()
    except (BackendUnavailable, ImportError) as e:
        return f"unavailable: {e}"


@click.command()
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--threads", type=int, default=None, help="CPU threads of the fast backends.")
def backends(as_json: bool, threads: int | None) -> None:
    """List the backends, their devices and versions; unavailable ones with the reason."""
    from kernels.backends import AUTO_ORDER, BACKENDS, get_backend
    from kernels.runtime import BackendUnavailable

    out: dict[str, Any] = {"auto_order": list(AUTO_ORDER), "backends": {}}
    for name in BACKENDS:
        entry: dict[str, Any] = {}
        try:
            entry["default"] = get_backend(name, threads).describe()
            entry["available"] = True
        except (BackendUnavailable, ImportError) as e:
            entry["available"] = False
            entry["reason"] = str(e)
        entry["devices"] = _devices(name)
        out["backends"][name] = entry
    try:
        out["auto"] = get_backend("auto", threads).name
    except BackendUnavailable as e:
        out["auto"] = f"unavailable: {e}"
    if as_json:
        click.echo(json.dumps(out, indent=2))
        return
    for name, entry in out["backends"].items():
        if entry["available"]:
            d = entry["default"]
            vers = ", ".join(f"{k} {v}" for k, v in d.get("versions", {}).items())
            click.echo(f"{name:7s} available    default device: {d.get('device')} ({vers})")
        else:
            click.echo(f"{name:7s} unavailable  {entry['reason']}")
        devices = entry["devices"]
        if isinstance(devices, str):
            click.echo(f"        devices: {devices}")
            continue
        for dev in devices:
            state = "" if dev.get("available", True) else f"  unavailable: {dev.get('reason')}"
            label = dev.get("name") or ""
            extra = (f", {dev['type']}, {dev['compute_units']} units, {dev['memory_mib']} MiB"
                     if "compute_units" in dev else "")
            click.echo(f"        --device {dev['select']:7s} {label}{extra}{state}")
    click.echo(f"auto    → {out['auto']} (order: {', '.join(out['auto_order'])})")


def _sizes(value: str | None) -> list[tuple[int, int]] | None:
    if not value:
        return None
    out = []
    for item in value.replace(",", " ").split():
        try:
            w, h = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise InputError("--sizes", f"expected WIDTHxHEIGHT[,…], got {item!r}") from None
        if w < 64 or h < 64:
            raise InputError("--sizes", f"{item} is smaller than 64×64")
        out.append((w, h))
    return out


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout.")
@click.option("--sizes", default=None,
              help="WIDTHxHEIGHT list (default 640x480,2048x2048; 4096x4096 opt-in).")
@click.option("--repeats", type=int, default=5, show_default=True,
              help="Timed runs after a warm-up (the median is reported).")
@click.option("--quick", is_flag=True,
              help="640x480 only; no calibration, scaling or start-up runs.")
@click.option("--backends", "names", default=None, help="Comma list (default: all available).")
@click.option("--threads", type=int, default=None, help="CPU threads of the fast backends.")
@click.option("--baseline-levels", type=int, default=None,
              help="Candidate levels of the OpenCV baseline (default: calibrated).")
@click.option("--budget", type=float, default=150.0, show_default=True,
              help="Seconds of timed runs per measurement; fewer runs (reported) if over.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Markdown results (default benchmarks/RESULTS.md).")
@click.option("--no-write", is_flag=True, help="Do not write the markdown results.")
@click.option("--mrf/--no-mrf", "with_mrf", default=True, show_default=True,
              help="Also benchmark the MRF method against the geometric one, and its "
                   "optimisers' energies (benchmarks/MRF.md, mrf.json, mrf_energy.png).")
def bench(as_json: bool, sizes: str | None, repeats: int, quick: bool, names: str | None,
          threads: int | None, baseline_levels: int | None, budget: float, out: Path | None,
          no_write: bool, with_mrf: bool) -> None:
    """Benchmark the Δσ search of every backend against the plain OpenCV way, then the MRF
    method against the geometric method (``--quick``: one scene)."""
    from benchmarks import search as b
    from kernels.backends import BACKENDS

    if repeats < 1:
        raise InputError("--repeats", "must be at least 1")
    chosen = [n.strip() for n in names.split(",")] if names else None
    for n in chosen or []:
        if n not in BACKENDS:
            raise InputError("--backends", f"unknown backend {n!r} (known: {', '.join(BACKENDS)})")
    if baseline_levels is not None and baseline_levels < 2:
        raise InputError("--baseline-levels", "must be at least 2")
    size_list = _sizes(sizes) or ([(640, 480)] if quick else list(b.DEFAULT_SIZES))
    options = b.BenchOptions(sizes=size_list, repeats=repeats, quick=quick, backends=chosen,
                             threads=threads, baseline_levels=baseline_levels,
                             budget=budget if budget > 0 else None)

    def log(msg: str) -> None:
        print(f"bench: {msg}", file=sys.stderr, flush=True)

    report = b.run_bench(options, log)
    text = b.markdown(report)
    if not no_write:
        path = out or b.RESULTS
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial")
        tmp.write_text(text)
        tmp.replace(path)
        log(f"wrote {path}")
    if with_mrf:
        from benchmarks.mrf import bench_mrf

        log("MRF method against the geometric method (pipeline/bench_mrf.py)")
        out_dir = (out or b.RESULTS).parent
        # --quick: one scene, no annealing sweep, the auto backend only
        scope = ({"scenes": ("staircase",), "textures": ("gravel",), "sa_textures": (),
                  "energy_backend": "auto", "backends": ("auto",)} if quick
                 else {"backends": tuple(chosen or BACKENDS)})
        report["mrf"] = bench_mrf(out_dir, write=not no_write, **scope)
        log(f"wrote {out_dir / 'MRF.md'}" if not no_write else "MRF benchmark done")
    if as_json:
        click.echo(json.dumps(report, indent=2, default=float))
    else:
        print(text, file=sys.stderr)

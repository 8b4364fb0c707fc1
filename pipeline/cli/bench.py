"""``dfd bench``: how fast the kernels run here, against plain baselines (``benchmarks/``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from pipeline.errors import InputError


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
@click.option("--structured-light/--no-structured-light", "with_structured", default=True,
              show_default=True,
              help="Also time a 640×480 structured-light set on each backend against SciPy "
                   "curve_fit per profile (the accuracy runs: python -m "
                   "benchmarks.structured_light).")
def bench(as_json: bool, sizes: str | None, repeats: int, quick: bool, names: str | None,
          threads: int | None, baseline_levels: int | None, budget: float, out: Path | None,
          no_write: bool, with_mrf: bool, with_structured: bool) -> None:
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
    if with_structured:
        from benchmarks.structured_light import speed
        from kernels.backends import available_backends

        usable = [n for n, d in available_backends().items()
                  if isinstance(d, dict) and (chosen is None or n in chosen)]
        log("structured light: one 640×480 set per backend against curve_fit per profile")
        sl = report["structured_light"] = speed(usable, quick)
        for n in usable:
            log(f"structured light {n}: {sl[n]['wall_s']:.3f} s wall, {sl[n]['cpu_s']:.3f} s "
                f"CPU, {sl[n]['curve_fit_over_this']:.0f}× faster than curve_fit")
    if as_json:
        click.echo(json.dumps(report, indent=2, default=float))
    else:
        print(text, file=sys.stderr)

"""``make real``: every real stack in ``../shared/data/real/`` through the pipeline, with defaults.

For each stack: ``dfd ingest``, ``dfd register``, ``dfd depth``, ``dfd aif``, ``dfd propagate``,
then the depth PNG (as measured, and with pixels filled by the propagation) and the
all-in-focus PNG under ``out/real/<name>/``, and a ``summary.json`` with the timings and
valid fractions.
``--docs DIR`` also writes small JPEG versions (at most ``--width`` px wide) for the README,
beside a small copy of pcb-7's ``expected.jpg`` (the focus-stack project's result, MIT).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


def dfd(*args: object) -> float:
    """Run one ``dfd`` command in-process; its wall time in seconds."""
    from pipeline.cli import main

    start = time.perf_counter()
    code = main([str(a) for a in args])
    if code != 0:
        raise SystemExit(f"dfd {' '.join(map(str, args))} failed with exit code {code}")
    return time.perf_counter() - start


def small(src: Path, dst: Path, width: int) -> None:
    im = Image.open(src).convert("RGB")
    if im.width > width:
        im = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
    dst.parent.mkdir(parents=True, exist_ok=True)
    im.save(dst, quality=82, optimize=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "real")
    parser.add_argument("--data", type=Path, default=REAL)
    parser.add_argument("--docs", type=Path, default=None, help="write small JPEGs here")
    parser.add_argument("--width", type=int, default=480)
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"real: {args.data} not found; nothing to do", file=sys.stderr)
        return 0
    summary = {}
    for dump in sorted(p for p in args.data.iterdir() if p.is_dir()):
        name = dump.name
        out = args.out / name
        out.mkdir(parents=True, exist_ok=True)
        store = out / "stack.zarr"
        print(f"== {name}", file=sys.stderr, flush=True)
        times = {"ingest": dfd("ingest", "-q", "--overwrite", dump, store),
                 "register": dfd("register", "-q", store),
                 "depth": dfd("depth", "-q", store),
                 "aif": dfd("aif", "-q", store),
                 "propagate": dfd("propagate", "-q", store)}
        dfd("export", store, "--array", "depth", "--out", out / "depth.png")
        dfd("export", store, "--array", "depth_propagated", "--out", out / "depth_propagated.png")
        dfd("export", store, "--array", "aif", "--out", out / "aif.png")
        import zarr

        g = zarr.open_group(store, mode="r")
        summary[name] = {"frames": list(g["frames"].shape), "registered":
                         list(g["registered"].shape), "crop": g["registered"].attrs["dfd"]["crop"],
                         "method": g["depth"].attrs["dfd"]["method"],
                         "depth_unit": g.attrs["dfd"]["depth_unit"],
                         "valid": round(float(np.isfinite(g["depth"][...]).mean()), 3),
                         "valid_propagated": round(float(
                             np.isfinite(g["depth_propagated"][...]).mean()), 3),
                         "seconds": {k: round(v, 2) for k, v in times.items()}}
        if args.docs is not None:
            small(out / "depth.png", args.docs / f"{name}-depth.jpg", args.width)
            small(out / "depth_propagated.png", args.docs / f"{name}-depth-propagated.jpg",
                  args.width)
            small(out / "aif.png", args.docs / f"{name}-aif.jpg", args.width)
            expected = dump / "expected.jpg"
            if expected.exists():
                small(expected, args.docs / f"{name}-expected-focus-stack.jpg", args.width)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Single frames of the real stacks (``../shared/data/real/``) through ``--method defocus-map``.

A real stack has no true blur, but its own depth from focus says where each pixel is in focus
(``z*``, in frames), so frame ``k``'s blur should grow with ``|z* − k|``: the defocus distance
is the reference for the layering. For each stack: ``dfd ingest``, ``dfd register``, ``dfd
depth --method dff``, then ``dfd depth --method defocus-map --frame k`` for a middle frame;
reported is the Spearman rank correlation of the blur with ``|z* − k|`` over the pixels where
both are confident. Written: ``benchmarks/DEFOCUS_MAP_REAL.md``, ``benchmarks/results/
defocus_map_real.json`` and small JPEGs (frame, blur, ``|z* − k|``) in ``docs/defocus_map/``.

``python -m benchmarks.defocus_map_real [--out DIR]`` (stores go to ``DIR``, default
``out/defocus_map_real``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import stats

from benchmarks.common import machine_info, machine_line
from benchmarks.real_data import REAL, ROOT, dfd, small
from pipeline.stages.export import write_array
from pipeline.store.layout import open_store

STACKS = {"pcb-10": 5, "membrane-fluorescence": 9}  # stack: the frame mapped
DOCS = ROOT / "docs" / "defocus_map"


def run_stack(name: str, frame: int, out: Path) -> dict[str, object]:
    store = out / f"{name}.zarr"
    seconds = {"ingest": dfd("ingest", "-q", "--overwrite", REAL / name, store)}
    seconds["register"] = dfd("register", "-q", store)
    seconds["dff"] = dfd("depth", "-q", store, "--method", "dff")
    seconds["defocus_map"] = dfd("depth", "-q", store, "--method", "defocus-map",
                                 "--frame", frame)
    group = open_store(store)
    source = "registered" if "registered" in group else "frames"
    image = np.asarray(group[source][frame], np.float64)
    blur = np.asarray(group["defocus_map/blur"][0], np.float64)
    conf = np.asarray(group["defocus_map/confidence"][0], np.float64)
    z = np.asarray(group["depth"][...], np.float64)
    z_conf = np.asarray(group["confidence"][...], np.float64)
    defocus = np.abs(z - frame)
    ok = np.isfinite(defocus) & (z_conf > 0.2) & (conf > 0.05)
    rho = float(stats.spearmanr(blur[ok], defocus[ok]).statistic) if ok.sum() > 10 \
        else float("nan")
    rho_all = float(stats.spearmanr(blur[np.isfinite(defocus)],
                                    defocus[np.isfinite(defocus)]).statistic)
    DOCS.mkdir(parents=True, exist_ok=True)
    tmp = out / name
    tmp.mkdir(parents=True, exist_ok=True)
    full = float(np.iinfo(group[source].dtype).max) if group[source].dtype.kind in "ui" else 1.0
    Image.fromarray(np.clip(image / full * 255, 0, 255).astype(np.uint8)).save(tmp / "frame.png")
    write_array(blur.astype(np.float32), tmp / "blur.png", "blur", "px", "turbo")
    write_array(defocus.astype(np.float32), tmp / "defocus.png", "|z* - k|", "frames",
                "turbo")
    for part in ("frame", "blur", "defocus"):
        small(tmp / f"{part}.png", DOCS / f"{name}_{part}.jpg", 480)
    return {"stack": name, "frame": frame, "shape": list(blur.shape), "seconds": seconds,
            "spearman_confident": rho, "spearman_all": rho_all,
            "confident_share": float(ok.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "defocus_map_real")
    args = parser.parse_args()
    rows = [run_stack(name, frame, args.out) for name, frame in STACKS.items()]
    results = {"machine": machine_info(), "stacks": rows}
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "results" / "defocus_map_real.json").write_text(
        json.dumps(results, indent=1))
    lines = ["# Single frames of real stacks through `--method defocus-map`", "",
             "`python -m benchmarks.defocus_map_real`. Reference: the stack's own depth from "
             "focus `z*` (frames); frame k's blur should grow with `|z* − k|`. Spearman rank "
             "correlation of the blur map with it, over the pixels where both confidences are "
             "above 0.2 (dff) and 0.05 (defocus map), and over all pixels.", "",
             f"Machine: {machine_line(results['machine'])}.", "",
             "| stack | frame | size | Spearman (confident) | Spearman (all) "
             "| confident share | defocus-map s |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['stack']} | {r['frame']} | {r['shape'][1]}×{r['shape'][0]} "
                     f"| {r['spearman_confident']:.2f} | {r['spearman_all']:.2f} "
                     f"| {r['confident_share']:.0%} | {r['seconds']['defocus_map']:.1f} |")
    lines += ["", "Images in `docs/defocus_map/`: `NAME_frame.jpg`, `NAME_blur.jpg` (σ px), "
                  "`NAME_defocus.jpg` (`|z* − k|`, frames).", ""]
    (ROOT / "benchmarks" / "DEFOCUS_MAP_REAL.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Depth from defocus the plain way, with OpenCV: the whole-process baseline of benchmarks/e2e.py.

What a user would write from Ban et al. 2022 (§2.2, §3) without this project: read the dump's
TIFFs, pick four pairs ``(i, i + K)`` spread over the stack, and for each pair try 64 evenly
spaced signed relative blurs ``Δσ`` over the pair's range: blur the sharper frame with
``cv2.GaussianBlur`` (Eq. 22-23), subtract the other frame, square, sum over a 7×7 box
(``cv2.boxFilter``, Eq. 25) and keep the per-pixel argmin. ``Δσ`` becomes depth through a
lookup table of the thin-lens (or stage) blur model, and the depth map is the median over the
pairs. It uses NumPy, OpenCV and the standard library only; nothing of ``dfd``.

    python benchmarks/plain_opencv_dfd.py DUMP OUT.npy [--levels 64] [--pairs 4] [--k 4]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np


def read_frames(dump: Path, manifest: dict) -> np.ndarray:
    """The frames as float32 in ``[0, 1]`` (16-bit or 8-bit TIFFs as written by the camera)."""
    frames = []
    for f in manifest["frames"]:
        image = cv2.imread(str(dump / f["file"]), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise SystemExit(f"cannot read {dump / f['file']}")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = 1.0 / np.iinfo(image.dtype).max if image.dtype.kind in "ui" else 1.0
        frames.append(image.astype(np.float32) * np.float32(scale))
    return np.stack(frames)


def blur_model(manifest: dict):
    """``sigma(k, depth)``: the signed Gaussian spread (px) of frame ``k`` for a depth."""
    if manifest["sweep"] == "image_distance":
        o = manifest["optics"]
        f, r0, rho = o["focal_length_mm"], o["lens_radius_mm"], o["rho_px_per_mm"]
        v = [fr["image_distance_mm"] for fr in manifest["frames"]]
        return lambda k, d: rho * r0 * (v[k] * (1.0 / f - 1.0 / d) - 1.0)
    c = manifest["blur_slope_px"]  # a calibrated stage sweep: σ = c·(z_k − z*)
    z = [fr["stage_z"] for fr in manifest["frames"]]
    return lambda k, d: c * (z[k] - d)


def search_pair(a: np.ndarray, b: np.ndarray, candidates: np.ndarray, window: int) -> np.ndarray:
    """Per-pixel argmin over the candidates of the windowed re-blur error (ties: first)."""
    best = np.full(a.shape, np.inf, np.float32)
    delta = np.zeros(a.shape, np.float32)
    better = np.empty(a.shape, bool)
    for c in candidates:
        # Δσ ≥ 0: frame a is the blurrier, predicted from frame b; otherwise the other way
        source, target = (b, a) if c >= 0 else (a, b)
        sigma = abs(float(c))
        if sigma > 0:
            size = 2 * max(1, math.ceil(3.5 * sigma)) + 1
            predicted = cv2.GaussianBlur(source, (size, size), sigma,
                                         borderType=cv2.BORDER_REFLECT)
        else:
            predicted = source
        residual = cv2.subtract(predicted, target)
        residual = cv2.multiply(residual, residual)
        phi = cv2.boxFilter(residual, -1, (window, window), normalize=False,
                            borderType=cv2.BORDER_REFLECT)
        np.less(phi, best, out=better)
        np.copyto(best, phi, where=better)
        np.copyto(delta, np.float32(c), where=better)
    return delta


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--levels", type=int, default=64, help="Δσ candidates per pair")
    ap.add_argument("--pairs", type=int, default=4, help="pairs, spread over the stack")
    ap.add_argument("--k", type=int, default=4, help="frame step within a pair")
    ap.add_argument("--window", type=int, default=7, help="box window side (px)")
    args = ap.parse_args()

    manifest = json.loads((args.dump / "acquisition.json").read_text())
    frames = read_frames(args.dump, manifest)
    n = len(frames)
    sigma = blur_model(manifest)
    lo, hi = manifest["depth_range_mm" if manifest["sweep"] == "image_distance" else "z_range"]
    grid = np.linspace(lo, hi, 4096)
    starts = np.unique(np.round(np.linspace(0, n - 1 - args.k, args.pairs)).astype(int))
    depths = []
    for i in starts:
        j = i + args.k
        # u = Δσ|Δσ| = σ_i² − σ_j² is monotonic in depth over the working range
        u = sigma(i, grid) ** 2 - sigma(j, grid) ** 2
        ds = np.sign(u) * np.sqrt(np.abs(u))
        candidates = np.linspace(ds.min(), ds.max(), args.levels)
        delta = search_pair(frames[i], frames[j], candidates, args.window)
        order = np.argsort(ds)
        depths.append(np.interp(delta, ds[order], grid[order]).astype(np.float32))
    np.save(args.out, np.median(np.stack(depths), axis=0).astype(np.float32))


if __name__ == "__main__":
    main()

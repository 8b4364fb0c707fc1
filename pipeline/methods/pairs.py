"""What the K-pair methods share (§3): the pairs and their search intervals, and the fusion of
the pairs' Δσ into one depth map (Eq. 29 per pair, then the confidence-weighted mode)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kernels.fusion import fuse_pair_depths
from kernels.geometric.reference import default_k, k_pairs
from kernels.optics import Sweep, max_abs_delta_sigma
from pipeline.config.sections import DepthConfig, FusionConfig
from pipeline.errors import InputError, optics_errors
from pipeline.store.manifest import FocusSweep


@dataclass(frozen=True)
class PairPlan:
    """The pairs ``(i, i + K)`` of a stack, each one's Δσ interval (Eq. 30-37), and the
    largest ``|Δσ|`` any of them searches (what the blur bank must cover)."""

    depth_range: tuple[float, float]
    k: int
    pairs: tuple[tuple[int, int], ...]
    intervals: tuple[tuple[float, float], ...]
    reach: float

    @classmethod
    def of(cls, manifest: FocusSweep, depth: DepthConfig, sweep: Sweep) -> PairPlan:
        """From ``--depth-range`` (default: the manifest's working range) and ``--k``."""
        n = manifest.n_frames
        depth_range = (manifest.check_range(depth.depth_range, "--depth-range")
                       if depth.depth_range else manifest.working_range(sweep))
        k = depth.k or default_k(n)
        if not 1 <= k < n:
            raise InputError("--k", f"must be between 1 and {n - 1} for {n} frames, got {k}")
        pairs = tuple(k_pairs(n, k))
        with optics_errors():
            intervals = tuple(sweep.search_interval(i, j, depth_range) for i, j in pairs)
            reach = max_abs_delta_sigma(sweep, list(pairs), depth_range)
        return cls(depth_range, k, pairs, intervals, reach)

    def parameters(self) -> dict[str, Any]:
        """For the depth provenance."""
        return {"k": self.k, "pairs": [list(pr) for pr in self.pairs],
                "intervals": [list(iv) for iv in self.intervals],
                "depth_range": list(self.depth_range)}


def fuse_pairs(
    delta_sigma: np.ndarray,
    confidence: np.ndarray,
    sweep: Sweep,
    pairs: tuple[tuple[int, int], ...],
    depth_range: tuple[float, float],
    fusion: FusionConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each pair's Δσ ``(P, h, w)`` to depth (Eq. 29), then fused: ``(pair depths, pair
    confidences, depth, confidence)``. A pair's confidence is 0 where its depth is NaN."""
    depths = np.stack([sweep.depth_from_delta_sigma(delta_sigma[p], i, j)
                       for p, (i, j) in enumerate(pairs)]).astype(np.float32)
    pair_conf = np.where(np.isfinite(depths), confidence, 0).astype(np.float32)
    depth, conf = fuse_pair_depths(depths, pair_conf, depth_range, fusion.bins,
                                   fusion.min_confidence)
    return depths, pair_conf, depth, conf

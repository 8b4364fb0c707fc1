"""The OpenCV baseline, and the bench's plumbing on a tiny stack (no timing assertions)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import ndimage

from benchmarks import baseline_opencv
from benchmarks import search as bench
from kernels.backends import BackendSpec, get_backend
from kernels.runtime import BackendUnavailable
from pipeline.store.manifest import parse_manifest
from tests.conftest import run_cli


@pytest.mark.parametrize("true_ds", [-2.2, 1.3])
def test_baseline_recovers_a_uniform_relative_blur(true_ds):
    rng = np.random.default_rng(2)
    sharp = ndimage.gaussian_filter(rng.random((60, 70)), 0.8).astype(np.float32) * 3
    base = ndimage.gaussian_filter(sharp, 1.0, mode="reflect", truncate=5)
    other = ndimage.gaussian_filter(base, abs(true_ds), mode="reflect", truncate=5)
    i1, i2 = (other, base) if true_ds > 0 else (base, other)
    out = baseline_opencv.search_stack(np.stack([i1, i2]), [(0, 1)], [(-4.0, 4.0)], levels=81)
    inner = out[0, 10:-10, 10:-10]
    assert np.median(inner) == pytest.approx(true_ds, abs=0.1 + 1e-6)  # grid step 0.1
    assert out.dtype == np.float32 and out.shape == (1, 60, 70)


@pytest.fixture(scope="module")
def tiny_stack():
    """A 13-frame gradient stack of the demo optics, rendered at 96×72 (not cached)."""
    from kernels.render import defocus, sensor_noise
    from pipeline.simulate.focus_stack import (
        SimulationSpec,
        _scene_depths,
        height_map,
        load_texture,
    )

    spec = SimulationSpec(width=96, height=72)
    shape = (72, 96)
    depth, sweep, manifest = _scene_depths(spec, height_map("gradient", shape))
    sharp = load_texture("gravel", shape, False)
    rng = np.random.default_rng(0)
    frames = np.stack([sensor_noise(defocus(sharp, sweep.sigma(depth, k)), rng, 30000, 0.004)
                       for k in range(spec.frames)])
    return bench._stack(frames, depth.astype(np.float32), parse_manifest(manifest), "96x72")


def test_bench_size_reports_speed_agreement_and_accuracy(tiny_stack, monkeypatch):
    monkeypatch.setattr(bench, "CROP", 48)
    backends = {}
    for name in ("numpy", "opencl"):
        try:
            backends[name] = get_backend(BackendSpec(name))
            backends[name].describe()
        except (BackendUnavailable, ImportError):
            backends.pop(name, None)
    options = bench.BenchOptions(sizes=[(96, 72)], repeats=1)
    report = {"roofline": {"memory_gbps": 1.0, "fma": {"gflops": 100.0, "device": "x"}}}
    row = bench.bench_size(tiny_stack, backends, 11, options, report, lambda m: None)
    assert row["size"] == "96x72" and row["pairs"] == 8
    base = row["baseline"]
    assert base["levels"] == 11 and base["pairs_timed"] == 2
    # timings are recorded, not judged: how fast a backend is belongs to the benchmark
    timed = [base["ms_per_pair"]]
    for name, entry in row["results"].items():
        timed += [entry["ms_per_pair"], entry["mpixel_per_s"], entry["speedup_vs_baseline"]]
        if name != "numpy":
            agree = entry["vs_reference_on_crop"]
            assert agree["delta_sigma_within_eps"] >= 0.995
            assert agree["depth_rms_diff_of_range"] < 0.001
    assert all(math.isfinite(x) for x in timed), timed
    report.update(date="today", machine=bench.machine_info(), versions=bench.versions(),
                  options=bench._options_dict(options), baseline_levels=11, sizes=[row],
                  backends={n: b.describe() for n, b in backends.items()}, unavailable={},
                  search=bench.search_summary(tiny_stack))
    text = bench.markdown(report)
    assert "| 96x72 | OpenCV baseline (11 levels)" in text and "no GPU" in text
    assert f"window R = {tiny_stack.params.window_radius} (shiftable windows)" in text
    json.dumps(report, default=float)  # the --json output is plain JSON


def test_calibration_picks_the_fewest_levels_that_match(tiny_stack, monkeypatch):
    monkeypatch.setattr(bench, "CALIBRATION_LEVELS", (3, 41))
    cal = bench.calibrate(tiny_stack, get_backend(BackendSpec("numpy")), "numpy", lambda m: None)
    rms = {t["levels"]: t["delta_sigma_rms"] for t in cal["baseline"]}
    assert rms[41] < rms[3]  # a finer grid is more accurate
    assert cal["chosen_levels"] in (3, 41)
    if cal["matched"]:
        assert rms[cal["chosen_levels"]] <= cal["ours_delta_sigma_rms"]


def test_flop_model_grows_with_pixels(tiny_stack):
    small = bench.flops_per_stack(tiny_stack.plan, tiny_stack.bank, (72, 96))
    large = bench.flops_per_stack(tiny_stack.plan, tiny_stack.bank, (144, 192))
    assert large == pytest.approx(4 * small, rel=0.1)


def test_mirror_tiling_is_half_sample_symmetric():
    np.testing.assert_array_equal(bench._mirror(7, 3), [0, 1, 2, 2, 1, 0, 0])


@pytest.mark.parametrize("args,field", [(["--sizes", "12x"], "--sizes"),
                                        (["--sizes", "32x32"], "--sizes"),
                                        (["--repeats", "0"], "--repeats"),
                                        (["--backends", "cuda"], "--backends")])
def test_bench_bad_options_exit_2(args, field, capsys):
    assert run_cli("bench", "--no-write", *args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0]


def test_dfd_backends_lists_every_backend_as_json(capsys):
    assert run_cli("backends", "--json") == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["backends"]) == {"numpy", "taichi", "opencl"}
    for entry in out["backends"].values():
        assert entry["available"] or entry["reason"]
    assert out["backends"]["numpy"]["available"]

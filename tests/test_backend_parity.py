"""Every fast backend against the NumPy reference of the Δσ search (kernels/geometric.py).

Random textures and height maps, random optics inside valid ranges, sizes that are not
multiples of a tile, a strip or a vector (97×131 spans two strips and several work-groups;
23×19 is smaller than the widest blur kernel, so edges reflect more than once).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from kernels.backends import BACKENDS, BackendSpec, get_backend
from kernels.fusion import fuse_pair_depths
from kernels.geometric import reference as geo
from kernels.geometric.plan import level_table, reflect_index
from kernels.noise import stack_noise_sigma
from kernels.optics import ImageDistanceSweep, StageSweep, ThinLens, max_abs_delta_sigma
from kernels.render import defocus, sensor_noise
from kernels.runtime import BackendUnavailable
from kernels.scale_space import BlurBank
from pipeline.config.sections import PipelineConfig
from tests.conftest import gpu_present, run_cli


def _random_stack(seed: int, shape: tuple[int, int], stage: bool = False):
    """A rendered stack with random optics, texture and surface; its sweep and search plan."""
    rng = np.random.default_rng(seed)
    h, w = shape
    n = int(rng.integers(5, 9))
    texture = ndimage.gaussian_filter(rng.random(shape), rng.uniform(0.7, 1.5))
    texture = ((texture - texture.min()) / np.ptp(texture) * 0.8 + 0.1).astype(np.float32)
    surface = ndimage.gaussian_filter(rng.random(shape), rng.uniform(4, 12))
    surface = (surface - surface.min()) / np.ptp(surface)
    max_blur = rng.uniform(2.0, 4.5)  # px of blur at the far end of the range
    if stage:
        z = tuple(float(k) for k in range(n))
        sweep = StageSweep(z, blur_slope=max_blur / (n - 1), blur_floor=rng.uniform(0, 0.5))
        depth_range = (0.0, float(n - 1))
    else:
        focal = rng.uniform(15, 40)
        lo = focal * rng.uniform(1.4, 3.0)
        hi = lo * (1 + rng.uniform(0.004, 0.02))
        radius = rng.uniform(1.5, 5.0)
        s = np.linspace(1 / focal - 1 / lo, 1 / focal - 1 / hi, n)
        v = 1 / s
        # choose ρ so that the far end is blurred by max_blur in the frame focused at the other
        rho = max_blur / (radius * abs(v[-1] * (1 / focal - 1 / lo) - 1))
        sweep = ImageDistanceSweep(ThinLens(focal, radius, rho), tuple(float(x) for x in v))
        depth_range = (lo, hi)
    margin = 0.05 * (depth_range[1] - depth_range[0])
    depth = depth_range[0] + margin + surface * (depth_range[1] - depth_range[0] - 2 * margin)
    frames = np.stack([sensor_noise(defocus(texture, sweep.sigma(depth, k)), rng, 30000, 0.003)
                       for k in range(n)])
    k = int(rng.integers(1, max(2, n // 2) + 1))
    pairs = geo.k_pairs(n, k)
    intervals = [sweep.search_interval(i, j, depth_range) for i, j in pairs]
    bank = BlurBank.covering(max_abs_delta_sigma(sweep, pairs, depth_range))
    return frames, sweep, depth_range, pairs, intervals, bank, stack_noise_sigma(frames)


def _fused(sweep, depth_range, pairs, found):
    depths = np.stack([sweep.depth_from_delta_sigma(found.delta_sigma[p], i, j)
                       for p, (i, j) in enumerate(pairs)]).astype(np.float32)
    conf = np.where(np.isfinite(depths), found.confidence, 0).astype(np.float32)
    return fuse_pair_depths(depths, conf, depth_range)[0]


CASES = [(0, (97, 131), False), (1, (97, 131), False), (2, (64, 70), True), (3, (23, 19), False)]
CASE_IDS = [f"seed{s}-{h}x{w}{'-stage' if st else ''}" for s, (h, w), st in CASES]
# what `dfd depth` runs (configs/pipeline/default.toml), and a small centred window
PARAMS = {"shipped": PipelineConfig().geometric.params(),
          "centred-R2": geo.GeometricParams(window_radius=2, shiftable_windows=False)}


@pytest.mark.parametrize("params", PARAMS.values(), ids=PARAMS.keys())
@pytest.mark.parametrize("seed,shape,stage", CASES, ids=CASE_IDS)
def test_backend_matches_reference(backend, seed, shape, stage, params):
    frames, sweep, depth_range, pairs, intervals, bank, noise = _random_stack(seed, shape, stage)
    ref = geo.search_stack(frames, pairs, intervals, bank, params, noise)
    out = backend.search_stack(frames, pairs, intervals, bank, params, noise)

    for name in ("delta_sigma", "residual", "confidence"):
        got = getattr(out, name)
        assert got.shape == ref.delta_sigma.shape and got.dtype == np.float32, name
        assert np.all(np.isfinite(got)), name
    within = np.abs(out.delta_sigma - ref.delta_sigma) <= params.epsilon
    assert within.mean() >= 0.995, f"Δσ within ε on only {100 * within.mean():.2f} % of pixels"
    close = np.isclose(out.residual, ref.residual, rtol=1e-3, atol=1e-7)
    assert close[within].mean() >= 0.99
    assert np.mean(np.abs(out.confidence - ref.confidence) < 0.02) >= 0.99

    d_ref = _fused(sweep, depth_range, pairs, ref)
    d_out = _fused(sweep, depth_range, pairs, out)
    both = np.isfinite(d_ref) & np.isfinite(d_out)
    assert np.mean(np.isfinite(d_ref) == np.isfinite(d_out)) >= 0.995
    span = depth_range[1] - depth_range[0]
    rms = np.sqrt(np.mean((d_out[both] - d_ref[both]) ** 2))
    assert rms < 0.001 * span, f"fused depth RMS differs by {100 * rms / span:.3f} % of the range"


@pytest.mark.parametrize("width", [1, 8])
def test_opencl_vector_widths_match_reference(width, geometric_opencl, monkeypatch):
    """The GPU code path (one column per work-item) and the AVX2 one, run on this CPU."""
    gocl = geometric_opencl
    monkeypatch.setattr(gocl, "VECTOR_WIDTH", width)
    frames, sweep, depth_range, pairs, intervals, bank, noise = _random_stack(7, (45, 77))
    params = geo.GeometricParams()
    ref = geo.search_stack(frames, pairs, intervals, bank, params, noise)
    out = gocl.search_stack(frames, pairs, intervals, bank, params, noise)
    assert np.mean(np.abs(out.delta_sigma - ref.delta_sigma) <= params.epsilon) >= 0.995
    assert np.mean(np.abs(out.confidence - ref.confidence) < 0.02) >= 0.99


def test_backend_is_deterministic_and_ignores_frames_no_pair_reads(backend):
    frames, sweep, depth_range, pairs, intervals, bank, noise = _random_stack(5, (40, 52))
    params = geo.GeometricParams()
    a = backend.search_stack(frames, pairs, intervals, bank, params, noise)
    extra = np.concatenate([frames, np.full_like(frames[:1], np.nan)])  # an unused frame
    b = backend.search_stack(extra, pairs, intervals, bank, params, noise)
    np.testing.assert_array_equal(a.delta_sigma, b.delta_sigma)
    np.testing.assert_array_equal(a.confidence, b.confidence)


def test_backend_refuses_a_bank_that_does_not_cover_the_search(backend):
    with pytest.raises(ValueError, match="blur bank"):
        backend.search_stack(np.zeros((2, 16, 16), np.float32), [(0, 1)], [(-3.0, 3.0)],
                             BlurBank.covering(2.0), geo.GeometricParams(), 0.0)


# ---------------------------------------------------------------------- devices and errors

def _taichi_gpu_probe(arch: str) -> subprocess.CompletedProcess:
    """Ask for a Taichi GPU arch in a fresh process (one Taichi runtime per process)."""
    code = (
        "from kernels.backends import BackendSpec, get_backend\n"
        "from kernels.runtime import BackendUnavailable\n"
        f"try:\n    get_backend(BackendSpec('taichi', device={arch!r})).describe()\n"
        "except BackendUnavailable as e:\n    print('UNAVAILABLE', e)\n"
        "else:\n    print('STARTED')\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("arch", ["cuda", "vulkan"])
def test_missing_taichi_gpu_is_an_error_not_a_fallback(arch):
    pytest.importorskip("taichi")
    from kernels.geometric.taichi import devices

    if next(d for d in devices() if d["select"] == arch)["available"]:
        pytest.skip(f"this machine has {arch}; the missing-device path cannot be tested")
    proc = _taichi_gpu_probe(arch)
    assert proc.returncode == 0, proc.stderr
    assert "UNAVAILABLE" in proc.stdout and arch in proc.stdout, proc.stdout


def test_unknown_taichi_device_is_refused():
    pytest.importorskip("taichi")
    with pytest.raises(BackendUnavailable, match="cpu, cuda, vulkan or gpu"):
        get_backend(BackendSpec("taichi", device="tpu")).search_stack(
            np.zeros((2, 8, 8), np.float32), [(0, 1)], [(-1.0, 1.0)], BlurBank.covering(1.0),
            geo.GeometricParams(), 0.0)


@pytest.mark.parametrize("device", ["gpu", "no-such-device-name", "7:3"])
def test_missing_opencl_device_raises_backend_unavailable(device):
    pytest.importorskip("pyopencl")
    from kernels.geometric.opencl import devices

    if device == "gpu" and any(d["type"] == "gpu" for d in devices()):
        pytest.skip("this machine has an OpenCL GPU")
    with pytest.raises(BackendUnavailable):
        get_backend(BackendSpec("opencl", device=device)).search_stack(
            np.zeros((2, 8, 8), np.float32), [(0, 1)], [(-1.0, 1.0)], BlurBank.covering(1.0),
            geo.GeometricParams(), 0.0)


def test_dfd_depth_with_a_missing_device_exits_2(small_dump, tmp_path, capsys):
    pytest.importorskip("pyopencl")
    from kernels.geometric.opencl import devices

    if any(d["type"] == "gpu" for d in devices()):
        pytest.skip("this machine has an OpenCL GPU")
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    capsys.readouterr()
    assert run_cli("depth", "-q", store, "--backend", "opencl", "--device", "gpu") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "GPU" in err[0]
    assert not (store / "depth").exists()


@pytest.mark.parametrize("args", [
    ["--device", "gpu"],                                   # the auto backend
    ["--backend", "auto", "--device", "gpu", "--method", "mrf"],
    ["--backend", "opencl", "--device", "gpu", "--method", "mrf"],
    ["--backend", "numpy", "--device", "gpu"],
], ids=["auto", "auto-mrf", "opencl-mrf", "numpy"])
def test_a_gpu_asked_for_and_missing_is_an_error_for_every_backend(small_dump, tmp_path, capsys,
                                                                    args):
    """No silent fallback: not for ``auto`` (which once ran NumPy), not for the MRF."""
    if gpu_present():
        pytest.skip("this machine has a GPU")
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    capsys.readouterr()
    assert run_cli("depth", "-q", store, *args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gpu" in err[0].lower(), err
    assert not (store / "depth").exists()


def test_the_device_reaches_the_calibration_of_an_uncalibrated_sweep(tmp_path, capsys):
    """The blur-slope self-calibration runs kernels too; it gets the same backend and device."""
    from pipeline.simulate.focus_stack import SimulationSpec, simulate
    if gpu_present():
        pytest.skip("this machine has a GPU")
    dump = tmp_path / "dump"
    simulate(SimulationSpec(width=64, height=48, frames=7, sweep="stage"), dump, quiet=True)
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", dump, store) == 0
    capsys.readouterr()
    assert run_cli("depth", "-q", store, "--method", "geometric", "--backend", "opencl",
                   "--device", "gpu") == 2
    assert "gpu" in capsys.readouterr().err.lower()


def test_threads_reach_pocl_and_taichi():
    """``threads`` caps PoCL's compute units and Taichi's CPU threads (read at start-up, so in
    a fresh process)."""
    code = (
        "import json\n"
        "from kernels.backends import BackendSpec, get_backend\n"
        "out = {}\n"
        "for name in ('opencl', 'taichi'):\n"
        "    try:\n"
        "        out[name] = get_backend(BackendSpec(name, threads=1)).describe()\n"
        "    except Exception as e:\n"
        "        out[name] = str(e)\n"
        "print(json.dumps(out))\n")
    import json
    import os

    env = {k: v for k, v in os.environ.items()
           if k not in ("POCL_CPU_MAX_CU_COUNT", "POCL_MAX_PTHREAD_COUNT")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr

    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if isinstance(out["opencl"], dict):
        assert out["opencl"]["compute_units"] == 1
    if isinstance(out["taichi"], dict):
        assert out["taichi"]["threads"] == 1
    if not any(isinstance(v, dict) for v in out.values()):
        pytest.skip(f"no fast backend starts here: {out}")


# ----------------------------------------------------------------------------- end to end

@pytest.fixture(scope="module")
def reference_store(small_dump, tmp_path_factory):
    store = tmp_path_factory.mktemp("parity") / "numpy.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--backend", "numpy") == 0
    return store


def test_dfd_depth_end_to_end(backend, reference_store, small_dump, tmp_path):
    """``dfd depth --backend X`` on a small store gives the reference's depth."""
    import zarr

    store = tmp_path / f"{backend.name}.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--backend", backend.name) == 0
    a, b = zarr.open_group(store, mode="r"), zarr.open_group(reference_store, mode="r")
    assert a.attrs["dfd"]["arrays"]["depth"]["backend"] == backend.name
    da, db = a["depth"][...], b["depth"][...]
    lo, hi = a.attrs["dfd"]["arrays"]["depth"]["parameters"]["depth_range"]
    both = np.isfinite(da) & np.isfinite(db)
    assert np.mean(np.isfinite(da) == np.isfinite(db)) >= 0.995
    assert np.sqrt(np.mean((da[both] - db[both]) ** 2)) < 0.001 * (hi - lo)


def test_tiled_depth_matches_whole_image(backend, tmp_path):
    """Tiles of 48 px with halos give the whole image's result, with the shipped defaults.

    Window sums are exact integers, so no sum depends on where a strip or tile starts, and the
    per-pixel arithmetic after them is the same floating-point work. Only its rounding may
    differ: a compiler may fuse a multiply-add in a vectorised loop body and not in its
    remainder, and where a pixel falls relative to the vector lanes depends on the tile. That
    changes Φ by about one ulp (1e-7 relative), which can only flip a decision where two
    candidates tie to that precision. So: nearly every pixel agrees to float rounding, and the
    rare tie flips are bounded by their share. A halo or tiling error would instead corrupt
    every tile border (tens of percent of this image's pixels).
    """
    import zarr

    from pipeline.config import load_pipeline_config
    from pipeline.simulate.focus_stack import SimulationSpec, simulate
    from pipeline.stages.depth import run_depth
    from pipeline.store.ingest import ingest

    dump = tmp_path / "dump"
    simulate(SimulationSpec(scene="staircase", texture="brick", width=101, height=77,
                            frames=6, seed=3), dump, quiet=True)
    whole = ingest(dump, tmp_path / "whole.zarr", tile=512, quiet=True)
    tiled = ingest(dump, tmp_path / "tiled.zarr", tile=48, quiet=True)
    config = load_pipeline_config(overrides={
        "depth": {"backend": backend.name}, "geometric": {"tile": 0, "keep_intermediates": True}})
    assert config.geometric.shiftable_windows and config.geometric.window_radius == 4
    for store in (whole, tiled):
        run_depth(store, config, quiet=True)
    a, b = zarr.open_group(whole, mode="r"), zarr.open_group(tiled, mode="r")
    lo, hi = a.attrs["dfd"]["arrays"]["depth"]["parameters"]["depth_range"]
    tolerance = {"pairs/delta_sigma": 1e-5, "pairs/confidence": 1e-5,  # px; [0, 1]
                 "depth": 1e-6 * hi, "confidence": 1e-5}               # float32 rounding
    for name, tol in tolerance.items():
        x, y = b[name][...], a[name][...]
        same = (np.abs(x - y) <= tol) | (np.isnan(x) & np.isnan(y))
        assert same.mean() >= 0.99, (name, same.mean())
    da, db = a["depth"][...], b["depth"][...]
    both = np.isfinite(da) & np.isfinite(db)
    assert np.mean(np.isfinite(da) == np.isfinite(db)) >= 0.995
    assert np.sqrt(np.mean((da[both] - db[both]) ** 2)) < 1e-4 * (hi - lo)


def test_auto_backend_is_recorded_as_the_one_that_ran(small_dump, tmp_path):
    import zarr

    store = tmp_path / "auto.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--backend", "auto") == 0
    ran = zarr.open_group(store, mode="r").attrs["dfd"]["arrays"]["depth"]["backend"]
    assert ran == get_backend(BackendSpec("auto")).name and ran in BACKENDS


# ------------------------------------------------------------------ the shared work plan

def test_reflect_index_is_scipy_reflect_for_any_overhang():
    """``base[reflect_index(i + t)]`` is scipy's ``mode="reflect"`` value at offset ``t``."""
    rng = np.random.default_rng(1)
    for n in (1, 2, 5, 13):
        base = rng.random(n)
        big = 3 * n + 2
        for t in range(-big, big + 1):
            kernel = np.zeros(2 * big + 1)
            kernel[big + t] = 1.0  # correlate1d: out[i] = ext[i + t]
            want = ndimage.correlate1d(base, kernel, mode="reflect")
            np.testing.assert_array_equal(base[reflect_index(np.arange(n) + t, n)], want)


def test_level_table_plus_one_step_is_searchsorted():
    bank = BlurBank.covering(7.0)
    n = bank.n_levels
    gaps = np.diff(np.sqrt(bank.variances))
    cells = max(1024, int(np.ceil(2 * np.sqrt(bank.variances[-1]) / gaps.min())))
    table, inv_cell = level_table(bank, n, cells)
    var = bank.variances.astype(np.float32)
    rng = np.random.default_rng(0)
    c = np.concatenate([rng.uniform(0, np.sqrt(var[-1]), 20000), np.sqrt(var)]).astype(np.float32)
    t = c * c
    k = table[np.minimum((c * np.float32(inv_cell)).astype(int), cells - 1)]
    k = np.where(np.append(var, np.inf)[k + 1] <= t, k + 1, k)
    want = np.clip(np.searchsorted(var, t, side="right") - 1, 0, n - 1)
    np.testing.assert_array_equal(k, want)

"""All-in-focus fusion: sparse coding, dictionary learning, the DWT + SR fusion, the pick and
argmax fusions, and ``dfd aif`` through the store."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from scipy import ndimage

from kernels import aif
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.store.layout import open_store
from tests.conftest import assert_no_unfinished_runs, run_cli


def _texture(shape, seed=0):
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.random(shape), 0.8)
    return ((img - img.min()) / np.ptp(img)).astype(np.float32)


def _two_plane_stack(shape=(64, 80), n=5):
    """The left half is in focus in frame 1, the right half in frame 3; blur grows 1 px per
    frame away from focus."""
    sharp = _texture(shape)
    left = np.zeros(shape, bool)
    left[:, : shape[1] // 2] = True
    frames = []
    for k in range(n):
        a = ndimage.gaussian_filter(sharp, abs(k - 1) * 1.0) if k != 1 else sharp
        b = ndimage.gaussian_filter(sharp, abs(k - 3) * 1.0) if k != 3 else sharp
        frames.append(np.where(left, a, b))
    return np.stack(frames).astype(np.float32), sharp


def _psnr(a, b):
    return 10 * np.log10(1.0 / np.mean((np.asarray(a, float) - b) ** 2))


def test_omp_codes_are_sparse_least_squares_fits():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 12)).astype(np.float32)
    d = aif.learn_dictionary(x, 24, 2, 2, rng)
    np.testing.assert_allclose(np.linalg.norm(d, axis=0), 1.0, rtol=1e-5)
    codes = aif.omp(x, d, 2)
    assert np.all((codes != 0).sum(axis=1) <= 2)
    for row, xx in zip(codes[:20], x[:20], strict=True):
        idx = np.nonzero(row)[0]
        best = np.linalg.lstsq(d[:, idx], xx, rcond=None)[0]
        np.testing.assert_allclose(row[idx], best, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(aif.omp_activity(x, d, 2, chunk=37), np.abs(codes).sum(1),
                               rtol=1e-6)
    one = aif.omp(x, d, 1)
    np.testing.assert_allclose(np.abs(one).sum(1), np.abs(x @ d).max(1), rtol=1e-6)


def test_learned_dictionary_beats_its_random_start():
    rng = np.random.default_rng(1)
    basis = rng.normal(size=(6, 12))
    pairs = np.stack([rng.choice(6, 2, replace=False) for _ in range(2000)])
    coef = rng.normal(size=(2000, 2, 1))
    x = (coef * basis[pairs]).sum(axis=1).astype(np.float32)
    x += rng.normal(0, 0.01, x.shape).astype(np.float32)
    err = []
    for iterations in (0, 8):
        d = aif.learn_dictionary(x, 8, 2, iterations, np.random.default_rng(2))
        xn = x / np.linalg.norm(x, axis=1, keepdims=True)
        err.append(np.linalg.norm(xn - aif.omp(xn, d, 2) @ d.T))
    assert err[1] < 0.3 * err[0]


def test_patches_and_their_spread_back():
    bands = np.random.default_rng(0).random((2, 3, 9, 11)).astype(np.float32)
    p = aif.level_patches(bands, 2, 1)
    assert p.shape == (2, 8, 10, 12)
    np.testing.assert_array_equal(p[1, 4, 5].reshape(3, 2, 2), bands[1, :, 4:6, 5:7])
    flat = aif.spread_to_coefficients(np.ones((2, 8, 10), np.float32), 2, 1, (9, 11))
    np.testing.assert_allclose(flat, 1.0)


def test_identical_frames_fuse_to_themselves():
    frame = _texture((50, 62), 3)
    out = aif.fuse_sparse(np.stack([frame] * 4), aif.AifParams())
    np.testing.assert_allclose(out, frame, atol=1e-5)


@pytest.mark.parametrize("params", [aif.AifParams(), aif.AifParams(wavelet="db2", levels=2,
                                                                   patch=4, stride=2)])
def test_sparse_fusion_recovers_both_planes(params):
    frames, sharp = _two_plane_stack()
    out = aif.fuse_sparse(frames, params)
    inner = (slice(4, -4), slice(4, -4))
    best_single = max(_psnr(f[inner], sharp[inner]) for f in frames)
    assert _psnr(out[inner], sharp[inner]) > best_single + 6


def test_colour_follows_the_luminance_decisions():
    frames, _ = _two_plane_stack()
    color = np.stack([frames, 0.5 * frames, frames**2], axis=-1)
    grey = aif.fuse_sparse(frames, aif.AifParams())
    out = aif.fuse_sparse(frames, aif.AifParams(), color=color)
    assert out.shape == frames.shape[1:] + (3,)
    np.testing.assert_allclose(out[..., 0], grey, atol=1e-5)
    np.testing.assert_allclose(out[..., 1], 0.5 * grey, atol=1e-5)


def test_pick_blends_seams_and_argmax_picks_pixels():
    frames, sharp = _two_plane_stack()
    index = np.where(np.arange(80)[None] < 40, 1.0, 3.0) * np.ones((64, 1))
    hard = aif.fuse_pick(frames, index, blend_sigma=0)
    np.testing.assert_array_equal(hard[:, :40], frames[1][:, :40])
    np.testing.assert_array_equal(hard[:, 40:], frames[3][:, 40:])
    soft = aif.fuse_pick(frames, index, blend_sigma=2.0)
    np.testing.assert_allclose(soft[:, :30], frames[1][:, :30], atol=1e-5)
    assert not np.allclose(soft[:, 38:42], hard[:, 38:42])
    picked, chosen = aif.fuse_argmax(frames)
    inner = (slice(4, -4), slice(4, -4))
    assert np.mean(chosen[:, 4:36] == 1) > 0.9 and np.mean(chosen[:, 44:-4] == 3) > 0.9
    assert _psnr(picked[inner], sharp[inner]) > 30


def test_params_are_validated():
    with pytest.raises(ValueError, match="wavelet"):
        aif.AifParams(wavelet="nope")
    with pytest.raises(ValueError, match="sparsity"):
        aif.AifParams(sparsity=3)


# --- through the store -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def colour_dump(tmp_path_factory):
    out = tmp_path_factory.mktemp("aif") / "colour"
    simulate(SimulationSpec(scene="staircase", texture="brick", width=96, height=72, frames=9,
                            sweep="stage", blur_slope=0.8, color=True, seed=3), out, quiet=True)
    return out


def test_dfd_aif_methods_on_a_colour_stack(colour_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", colour_dump, store) == 0
    truth = np.load(colour_dump / "ground_truth_aif.npy")
    scores = {}
    for method in ("pick", "argmax", "sr"):
        assert run_cli("aif", "-q", store, "--method", method) == 0
        g = open_store(store)
        out = g["aif"][...]
        assert out.shape == (72, 96, 3) and out.dtype == g["frames"].dtype
        assert g["aif"].attrs["dfd"]["method"] == method
        assert ("aif_index" in g) == (method != "sr")
        scores[method] = _psnr(out / 65535.0, truth)
    assert scores["sr"] > scores["argmax"]
    assert_no_unfinished_runs(store)
    png = tmp_path / "aif.png"
    assert run_cli("export", store, "--array", "aif", "--out", png) == 0
    from PIL import Image

    assert np.asarray(Image.open(png)).shape == (72, 96, 3)


def test_bad_aif_method_is_one_line_exit_2(small_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    capsys.readouterr()
    assert run_cli("aif", "-q", store, "--method", "median") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--method" in err[0]
    assert "aif" not in zarr.open_group(store, mode="r")


def test_blank_stack_fuses_without_a_dictionary():
    frames = np.full((4, 30, 36), 0.25, np.float32)
    np.testing.assert_allclose(aif.fuse_sparse(frames, aif.AifParams()), 0.25, atol=1e-6)

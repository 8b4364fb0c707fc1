"""Registration: pair alignment per model, the pose graph, the common crop, and ``dfd register``
on rendered stacks with known per-frame shift and magnification."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import zarr
from scipy import ndimage

from kernels import registration as rg
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.store.layout import open_store
from tests.conftest import assert_no_unfinished_runs, run_cli


def _texture(shape, seed=0):
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.random(shape), 1.5)
    img += 0.5 * ndimage.gaussian_filter(rng.random(shape), 4.0)
    return ((img - img.min()) / np.ptp(img)).astype(np.float32)


def _corner_error(m, truth, shape):
    h, w = shape
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    return float(np.abs(rg.apply(m, corners) - rg.apply(truth, corners)).max())


def _pair(shape, truth, seed=0, margin=32):
    """A fixed image and a moving one where the scene point at fixed ``p`` appears at
    ``truth·p``; both cut from a larger texture, so no border is made up."""
    h, w = shape
    big = _texture((h + 2 * margin, w + 2 * margin), seed)
    shift = np.array([[1.0, 0, margin], [0, 1.0, margin]])  # crop grid → big grid
    m_big = rg.compose(shift, rg.compose(truth, rg.invert(shift)))
    moving = cv2.warpAffine(big, m_big, big.shape[::-1], flags=cv2.INTER_CUBIC,
                            borderMode=cv2.BORDER_REFLECT)
    crop = (slice(margin, margin + h), slice(margin, margin + w))
    return big[crop], moving[crop]


@pytest.mark.parametrize("model, truth", [
    ("translation", [[1, 0, 2.7], [0, 1, -1.3]]),
    ("scale", [[1.006, 0, -0.4], [0, 1.006, 0.9]]),
    ("similarity", [[0.998, -0.012, 1.1], [0.012, 0.998, -2.2]]),
    ("affine", [[1.004, 0.006, 0.5], [-0.003, 0.995, 1.6]]),
])
def test_pair_alignment_recovers_each_model(model, truth):
    h, w = 150, 170
    # express the truth about the image centre as the models do
    truth = rg.compose(rg.compose(np.array([[1, 0, (w - 1) / 2], [0, 1, (h - 1) / 2]]),
                                  np.array(truth, float)),
                       np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2]]))
    img, moving = _pair((h, w), truth)
    result = rg.align_pair(img, moving, rg.RegistrationParams(model=model))
    assert _corner_error(result.transform, truth, img.shape) < 0.03
    assert result.residual < 0.2


def test_large_shift_is_found_by_phase_correlation_and_blur_does_not_bias():
    truth = np.array([[1, 0, 23.4], [0, 1, -17.8]])
    img, moving = _pair((160, 160), truth, seed=1)
    moving = cv2.GaussianBlur(moving, (0, 0), 2.0)  # a defocused neighbour
    result = rg.align_pair(img, moving, rg.RegistrationParams(model="translation"))
    assert _corner_error(result.transform, truth, img.shape) < 0.05


def test_transform_algebra():
    m = rg.similarity_about(1.01, (0.5, -2.0), (40.0, 30.0), angle=0.02)
    np.testing.assert_allclose(rg.compose(m, rg.invert(m)), rg.identity(), atol=1e-12)
    p = np.array([[3.0, 4.0], [70.0, 10.0]])
    np.testing.assert_allclose(rg.apply(rg.compose(m, m), p), rg.apply(m, rg.apply(m, p)))
    # a map on a grid downsampled by 2 (pyrDown: pixel i at 2i) and back is unchanged
    np.testing.assert_allclose(rg.change_grid(rg.change_grid(m, 2.0), 0.5), m, atol=1e-12)
    assert rg.project(m, "scale", (40.0, 30.0))[0, 1] == 0.0


def test_pose_graph_is_exact_on_consistent_pairs_and_rejects_an_outlier():
    n, ref, shape = 9, 4, (100, 120)
    c = ((shape[1] - 1) / 2, (shape[0] - 1) / 2)
    rng = np.random.default_rng(0)
    truth = [rg.similarity_about(1.003 ** (k - ref), tuple(rng.normal(0, 2, 2)) if k != ref
                                 else (0.0, 0.0), c) for k in range(n)]
    pairs = []
    for sep in (1, 2):
        for k in range(n):
            j = k - sep if k > ref else k + sep
            if 0 <= j < n and k != ref and (j - ref) * (k - ref) >= 0:
                pairs.append((j, k, rg.compose(truth[k], rg.invert(truth[j])), 1.0))
    out = rg.solve_pose_graph(n, ref, pairs, "scale", shape)
    assert max(_corner_error(o, t, shape) for o, t in zip(out, truth, strict=True)) < 1e-8
    # a failed pair where three links cross between {0, 1} and the rest: (2,1), (2,0), (3,1)
    bad = [p[:2] for p in pairs].index((2, 1))
    j, k, m, wt = pairs[bad]
    pairs[bad] = (j, k, rg.compose(np.array([[1, 0, 3.0], [0, 1, 0]]), m), wt)
    out = rg.solve_pose_graph(n, ref, pairs, "scale", shape)
    assert max(_corner_error(o, t, shape) for o, t in zip(out, truth, strict=True)) < 0.1


def test_common_crop_is_covered_by_every_frame():
    shape = (80, 100)
    c = ((shape[1] - 1) / 2, (shape[0] - 1) / 2)
    transforms = [rg.similarity_about(s, d, c) for s, d in
                  [(1.0, (0, 0)), (1.02, (1.5, -2.5)), (0.98, (-3.2, 0.7))]]
    ys, xs = rg.common_crop(np.array(transforms), shape)
    for m in transforms:
        assert rg.covered(m, shape, shape)[ys, xs].all()
    # one more row or column on any side would leave some frame
    grown = [(slice(ys.start - 1, ys.stop), xs), (slice(ys.start, ys.stop + 1), xs),
             (ys, slice(xs.start - 1, xs.stop)), (ys, slice(xs.start, xs.stop + 1))]
    for gy, gx in grown:
        if gy.start >= 0 and gx.start >= 0 and gy.stop <= shape[0] and gx.stop <= shape[1]:
            assert not all(rg.covered(m, shape, shape)[gy, gx].all() for m in transforms)


# --- rendered stacks -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def moving_dump(tmp_path_factory):
    out = tmp_path_factory.mktemp("reg") / "moving"
    simulate(SimulationSpec(scene="gradient", texture="gravel", width=200, height=160,
                            frames=21, sweep="stage", blur_slope=0.25, shift_px=1.5,
                            magnification_step=0.004, seed=4), out, quiet=True)
    return out


def _true_transforms(dump):
    truth = json.loads((dump / "ground_truth.json").read_text())
    h, w = truth["spec"]["height"], truth["spec"]["width"]
    c = ((w - 1) / 2, (h - 1) / 2)
    return [rg.similarity_about(t["scale"], tuple(t["shift"]), c)
            for t in truth["transforms"]], (h, w)


def test_rendered_stack_registers_to_a_tenth_of_a_pixel(moving_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", moving_dump, store) == 0
    assert run_cli("register", "-q", store) == 0
    g = open_store(store)
    reg = g["registered"]
    attrs = reg.attrs["dfd"]
    assert reg.dtype == g["frames"].dtype and reg.shape[0] == 21
    assert attrs["complete"] and attrs["reference_frame"] == 10 and attrs["model"] == "scale"
    assert_no_unfinished_runs(store)
    truth, shape = _true_transforms(moving_dump)
    y0, x0 = attrs["crop"]
    _, hh, ww = reg.shape
    corners = np.array([[x0, y0], [x0 + ww - 1, y0], [x0, y0 + hh - 1],
                        [x0 + ww - 1, y0 + hh - 1]], float)
    corner_errors = [np.abs(rg.apply(np.array(m), corners) - rg.apply(t, corners)).max()
                     for m, t in zip(attrs["transforms"], truth, strict=True)]
    ys, xs = np.mgrid[y0:y0 + hh:4, x0:x0 + ww:4]
    grid = np.stack([xs, ys], -1).reshape(-1, 2).astype(float)
    rms = np.sqrt(np.mean([np.sum((rg.apply(np.array(m), grid) - rg.apply(t, grid)) ** 2, -1)
                           for m, t in zip(attrs["transforms"], truth, strict=True)]))
    assert rms < 0.1 and max(corner_errors) < 0.2, (rms, corner_errors)
    # without registration the frames are off by pixels
    assert max(_corner_error(rg.identity(), t, shape) for t in truth) > 1.0

    # depth reads the registered frames, and eval crops the full-frame ground truth
    assert run_cli("depth", "-q", store) == 0
    g = open_store(store)
    assert g["depth"].shape == (hh, ww)
    assert g["depth"].attrs["dfd"]["input"] == "registered"
    assert g["depth"].attrs["dfd"]["crop"] == [y0, x0]
    capsys.readouterr()
    assert run_cli("eval", store, "--gt", moving_dump / "ground_truth_depth.npy") == 0
    registered_rms = json.loads(capsys.readouterr().out)["rms"]
    assert run_cli("depth", "-q", store, "--set", 'depth.input="frames"') == 0
    assert run_cli("eval", store, "--gt", moving_dump / "ground_truth_depth.npy") == 0
    unregistered_rms = json.loads(capsys.readouterr().out)["rms"]
    assert registered_rms < 0.8 * unregistered_rms


def test_colour_stack_gets_registered_colour(tmp_path):
    dump = tmp_path / "dump"
    simulate(SimulationSpec(width=64, height=48, frames=4, sweep="stage", shift_px=1.0,
                            color=True, seed=1), dump, quiet=True)
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", dump, store) == 0
    assert run_cli("register", "-q", store) == 0
    g = zarr.open_group(store, mode="r")
    n, h, w = g["registered"].shape
    assert g["registered_color"].shape == (n, h, w, 3)
    ref = g["registered"].attrs["dfd"]["reference_frame"]
    y0, x0 = g["registered"].attrs["dfd"]["crop"]
    # the reference frame is only cropped, not resampled
    np.testing.assert_array_equal(g["registered_color"][ref],
                                  g["color"][ref, y0:y0 + h, x0:x0 + w])


def test_bad_model_is_one_line_exit_2(small_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    capsys.readouterr()
    assert run_cli("register", "-q", store, "--model", "projective") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model" in err[0]
    assert "registered" not in zarr.open_group(store, mode="r")


def test_blank_or_noise_frames_fall_back_to_the_identity():
    """Nothing to align on: no crash, no made-up motion, the whole frame kept."""
    rng = np.random.default_rng(0)
    for frames in (np.full((5, 40, 50), 0.5, np.float32),
                   (0.5 + rng.normal(0, 0.01, (5, 40, 50))).astype(np.float32)):
        result = rg.register_stack(frames, rg.RegistrationParams())
        np.testing.assert_allclose(result.transforms, np.stack([rg.identity()] * 5), atol=1e-6)
        assert rg.common_crop(result.transforms, (40, 50)) == (slice(0, 40), slice(0, 50))


def test_pose_graph_leaves_frames_cut_off_from_the_reference_at_the_identity():
    shape = (50, 60)
    c = ((shape[1] - 1) / 2, (shape[0] - 1) / 2)
    m = rg.similarity_about(1.01, (1.0, -1.0), c)
    pairs = [(1, 0, m, 1.0), (1, 2, m, 1.0), (2, 3, m, 0.0), (3, 4, m, 1.0)]
    out = rg.solve_pose_graph(5, 1, pairs, "scale", shape)
    np.testing.assert_allclose(out[0], m, atol=1e-9)
    np.testing.assert_allclose(out[2], m, atol=1e-9)
    for k in (3, 4):  # only linked to each other: nothing ties them to frame 1
        np.testing.assert_allclose(out[k], rg.identity(), atol=1e-5)

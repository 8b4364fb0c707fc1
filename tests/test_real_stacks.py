"""The shared real stacks through register, depth and aif with defaults (skipped without
``../shared/data/real``)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.store.layout import open_store
from tests.conftest import SHARED_DATA, run_cli


def _stack(name):
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(reason=f"{path} is not here (the shared real data is missing)")
    return path


def _run_all(dump, store):
    assert run_cli("ingest", "-q", dump, store) == 0
    assert run_cli("register", "-q", store) == 0
    assert run_cli("depth", "-q", store) == 0
    assert run_cli("aif", "-q", store) == 0
    return open_store(store)


def test_tiny_colour_microscope_stack(tmp_path):
    """skeleton-zeiss: RGB multi-page TIFF with N = 3."""
    g = _run_all(_stack("skeleton-zeiss"), tmp_path / "s.zarr")
    n, h, w = g["registered"].shape
    assert n == 3 and h >= 100 and w >= 150
    assert g["depth"].attrs["dfd"]["method"] == "dff"
    depth, conf = g["depth"][...], g["confidence"][...]
    assert depth.shape == (h, w) and np.all(conf[np.isnan(depth)] == 0)
    finite = depth[np.isfinite(depth)]
    assert finite.size > 0.2 * depth.size and finite.min() >= 0 and finite.max() <= 2
    assert g["aif"].shape == (h, w, 3) and g["aif"].dtype == np.uint8


def test_fluorescence_stack_in_microns(tmp_path):
    """membrane-fluorescence: 19 frames, z spacing 0.278 µm in the ImageJ metadata.

    The stack is Poisson-limited: its noise grows from about 0.02 of full scale in the dark
    cell interiors to 0.05 on the bright membranes (the noise model, and the second
    difference of each pixel along z, agree), so depth from focus finds a peak it can trust
    on a small share of the pixels only, along the membranes."""
    g = _run_all(_stack("membrane-fluorescence"), tmp_path / "m.zarr")
    assert g.attrs["dfd"]["depth_unit"] == "um"
    transforms = np.array(g["registered"].attrs["dfd"]["transforms"])
    # a microscope stage barely moves: a few pixels at most, no magnification change
    assert np.abs(transforms[:, :, 2]).max() < 5 and np.abs(transforms[:, 0, 0] - 1).max() < 0.01
    depth = g["depth"][...]
    finite = depth[np.isfinite(depth)]
    z_top = 18 * 0.2779963333333333
    assert finite.size > 0.04 * depth.size and 0 <= finite.min() and finite.max() <= z_top
    assert g["aif"].shape == depth.shape

"""Random manifests and option values thrown at the validators (hypothesis).

Whatever comes in, a command exits 0, or exits 2 with one line on stderr and leaves no store
behind; never 1, never a traceback. The configuration validators alone are tried many times
(they run in microseconds); whole commands on a tiny stack a few dozen times.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.cli.options import cli_config
from pipeline.config import PipelineConfig, config_dict
from pipeline.errors import InputError
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store
from tests.conftest import run_cli, write_frames

SETTINGS = settings(deadline=None, database=None, derandomize=True, max_examples=60,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])
FEW = settings(SETTINGS, max_examples=30)

SCALARS = (st.none() | st.booleans() | st.integers(-10**12, 10**12)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
JSON = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=12)
NUMBERS = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**6, 10**6)
           | st.sampled_from([0, -1, 1e-300, 1e300, 25.0, 40.0, 66.2]))
FILES = st.sampled_from(["img_0.tif", "img_1.tif", "img_2.tif", "../img_0.tif",
                         "/etc/hostname", "", "missing.tif", "f" * 300 + ".tif",
                         "img_0.tif\x00.png", ".", "sub/../img_1.tif"]) | st.text(max_size=16)


@st.composite
def manifests(draw: st.DrawFn) -> object:
    """Mostly manifest-shaped objects with wrong pieces; sometimes anything at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(JSON)
    frames = []
    for k in range(draw(st.integers(0, 4))):
        frame = {"file": draw(FILES | JSON) if draw(st.integers(0, 5)) == 0 else
                 draw(FILES)}
        key = draw(st.sampled_from(["image_distance_mm", "stage_z", "z"]))
        frame[key] = draw(NUMBERS | JSON) if draw(st.booleans()) else 60.0 + k
        frames.append(frame)
    m: dict[str, object] = {"frames": frames}
    optional = {
        "format": st.sampled_from(["dfd-acquisition/1", "dfd-acquisition/2"]) | JSON,
        "sweep": st.sampled_from(["image_distance", "stage", "single", "views"]) | JSON,
        "optics": st.fixed_dictionaries({}, optional={
            k: NUMBERS | JSON for k in ("focal_length_mm", "lens_radius_mm", "rho_px_per_mm",
                                        "pixel_size_mm", "magnification")}) | JSON,
        "depth_range_mm": st.lists(NUMBERS, max_size=3) | JSON,
        "z_range": st.lists(NUMBERS, max_size=3) | JSON,
        "z_unit": st.sampled_from(["um", "frame", "mm"]) | JSON,
        "blur_slope_px": NUMBERS | JSON,
        "vendor": JSON,
    }
    for key, values in optional.items():
        if draw(st.booleans()):
            m[key] = draw(values)
    return m


@pytest.fixture(scope="module")
def three_frames(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("prop-dump")
    write_frames(root / "dump", [np.full((8, 10), 40 * k, np.uint8) for k in range(3)])
    return root / "dump"


def _one_line_or_success(code: int, err: str) -> None:
    assert code in (0, 2), err
    assert "Traceback" not in err, err
    if code == 2:
        assert len(err.strip().splitlines()) == 1, err


@SETTINGS
@given(manifest=manifests())
def test_random_manifests(three_frames, tmp_path, capsys, manifest):
    (three_frames / "acquisition.json").write_text(json.dumps(manifest))
    store = tmp_path / "s.zarr"
    code = run_cli("ingest", "-q", three_frames, store)
    _one_line_or_success(code, capsys.readouterr().err)
    if code == 0:
        open_store(store)
        shutil.rmtree(store)
    assert not (tmp_path / "s.zarr.partial").exists() and not store.exists()


def _setting(section_key: str, value: object) -> str:
    raw = value if isinstance(value, str) else json.dumps(value)
    return f"{section_key}={raw}"


KNOWN_KEYS = [f"{section}.{key}" for section, table in config_dict(PipelineConfig()).items()
              for key in table] + ["depth.k", "depth.depth_range", "depth.device",
                                   "schedule.address", "mrf.lambda"]


@settings(SETTINGS, max_examples=400)
@given(items=st.lists(st.tuples(st.sampled_from(KNOWN_KEYS) | st.text(max_size=12),
                                SCALARS | st.lists(NUMBERS, max_size=3)), max_size=4))
def test_random_config_values(items):
    """``--set`` items straight into the loader: a config, or an InputError naming the item
    (the command line prints it on one line, escaping what the user typed)."""
    try:
        cli_config(None, tuple(_setting(k, v) for k, v in items))
    except InputError as e:
        assert e.where and e.message


OPTIONS = st.one_of(
    st.tuples(st.just("--k"), st.integers(-3, 12) | st.sampled_from([10**9]) | st.text(max_size=3)),
    st.tuples(st.just("--threads"), st.integers(-3, 4)),
    st.tuples(st.just("--workers"), st.integers(-2, 3)),
    st.tuples(st.just("--method"), st.sampled_from(["geometric", "dff", "mrf", "auto", "x"])),
    st.tuples(st.just("--scheduler"), st.sampled_from(["sync", "threads", "magic"])),
    st.tuples(st.just("--blur-slope"), NUMBERS),
    st.tuples(st.just("--depth-range"), st.tuples(NUMBERS, NUMBERS)),
    st.tuples(st.just("--levels"), st.integers(-2, 12)),
    st.tuples(st.just("--iterations"), st.integers(-2, 3)),
    st.tuples(st.just("--lambda"), NUMBERS),
    st.tuples(st.just("--set"), st.sampled_from(["geometric.window_radius=1",
                                                  "geometric.window_radius=-1",
                                                  "fusion.min_confidence=2", "dff.measure=x",
                                                  "depth.input=registered", "mrf.tile_halo=7",
                                                  "depth.k=2.5"])),
)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("prop-store")
    simulate(SimulationSpec(scene="dome", width=24, height=20, frames=5), root / "d", quiet=True)
    return ingest(root / "d", root / "s.zarr", quiet=True)


@FEW
@given(options=st.lists(OPTIONS, max_size=3))
def test_random_depth_options(tiny_store, capsys, options):
    args = ["depth", "-q", tiny_store, "--backend", "numpy"]
    for flag, value in options:
        args += [flag, *(value if isinstance(value, tuple) else (value,))]
    _one_line_or_success(run_cli(*args), capsys.readouterr().err)


@FEW
@given(array=st.sampled_from(["frames", "depth", "pairs/depth", "color"]) | st.text(max_size=10),
       index=st.none() | st.integers(-2, 12),
       suffix=st.sampled_from([".npy", ".png", ".tif", ".txt", ""]))
def test_random_export_options(tiny_store, tmp_path, capsys, array, index, suffix):
    args = ["export", tiny_store, "--array", array, "--out", tmp_path / f"out{suffix}"]
    if index is not None:
        args += ["--index", index]
    _one_line_or_success(run_cli(*args), capsys.readouterr().err)

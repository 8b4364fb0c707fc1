"""The typed configuration: one strict loader, defaults in one place, errors that name the key."""

from __future__ import annotations

import tomllib
from dataclasses import fields

import pytest

from kernels import BackendSpec
from kernels.aif import AifParams
from kernels.focus import FocusParams
from kernels.geometric.reference import GeometricParams
from kernels.mrf.reference import MRFParams
from kernels.registration import RegistrationParams
from pipeline.config import config_dict, load_config, load_pipeline_config, with_overrides
from pipeline.config.loader import CONFIG_DIR, SECTIONS
from pipeline.config.sections import GeometricConfig, PipelineConfig, key_of
from pipeline.errors import InputError
from tests.conftest import run_cli


def test_default_toml_spells_out_exactly_the_dataclass_defaults():
    """Every key of default.toml is a field at its default, and every field with a default
    other than None is in the file (None defaults are shown commented out)."""
    shipped = tomllib.loads((CONFIG_DIR / "pipeline" / "default.toml").read_text())
    assert set(shipped) == set(SECTIONS)
    defaults = config_dict(PipelineConfig())
    for section, table in defaults.items():
        assert shipped[section] == table, section


def test_sections_take_their_kernels_defaults():
    config = PipelineConfig()
    assert config.geometric.params() == GeometricParams()
    assert config.mrf.params() == MRFParams()
    assert config.dff.params() == FocusParams()
    assert config.aif.params() == AifParams()
    assert config.register.params() == RegistrationParams()
    assert load_pipeline_config() == config


def test_every_toml_key_maps_to_a_field():
    assert key_of(SECTIONS["mrf"], "smoothness") == "lambda"
    for section, kind in SECTIONS.items():
        names = [key_of(kind, f.name) for f in fields(kind)]
        assert len(names) == len(set(names)), section


@pytest.mark.parametrize("settings,needle", [
    (["geometrik.window_radius=9"], "--set geometrik"),
    (["geometric.window_radus=9"], "--set geometric.window_radus"),
    (["geometric.window_radius=four"], "--set geometric.window_radius"),
    (["geometric.window_radius=-1"], "--set geometric.window_radius"),
    (["geometric.shiftable_windows=3"], "--set geometric.shiftable_windows"),
    (["mrf.lambda=-1"], "--set mrf.lambda"),
    (["depth.k=0"], "--set depth.k"),
    (["depth.input=everything"], "--set depth.input"),
    (["schedule.workers=0"], "--set schedule.workers"),
    (["mrf.tile_halo=abc"], "--set mrf.tile_halo"),
    (["fusion.min_confidence=2"], "--set fusion.min_confidence"),
    (["window_radius=4"], "--set"),
])
def test_bad_settings_name_where_they_came_from(settings, needle):
    with pytest.raises(InputError) as e:
        load_config(None, settings)
    assert needle in str(e.value)


def test_an_unknown_key_in_a_config_file_names_the_file(tmp_path):
    bad = tmp_path / "mine.toml"
    bad.write_text("[geometric]\nwindow_radius = 3\nwindow_radus = 5\n")
    with pytest.raises(InputError, match=r"mine\.toml: geometric\.window_radus"):
        load_config(str(bad))
    bad.write_text("[geometrik]\nwindow_radius = 3\n")
    with pytest.raises(InputError, match=r"mine\.toml: geometrik"):
        load_config(str(bad))


def test_options_are_named_as_the_user_typed_them():
    with pytest.raises(InputError, match=r"--k \(depth\.k\)"):
        load_config(None, (), {"depth": {"k": 0}}, {("depth", "k"): "--k"})


def test_dfd_backend_errors_name_the_variable(monkeypatch):
    monkeypatch.setenv("DFD_BACKEND", "cuda-magic")
    with pytest.raises(InputError, match="DFD_BACKEND"):
        load_config()
    monkeypatch.setenv("DFD_BACKEND", "numpy")
    assert load_config().depth.backend == "numpy"
    # an explicit option wins over the environment
    assert load_config(None, (), {"depth": {"backend": "opencl"}}).depth.backend == "opencl"


def test_layers_apply_in_order(tmp_path):
    mine = tmp_path / "mine.toml"
    mine.write_text("[geometric]\nwindow_radius = 3\npoints = 10\n")
    config = load_config(str(mine), ["geometric.window_radius=2"])
    assert (config.geometric.window_radius, config.geometric.points) == (2, 10)
    assert with_overrides(config, {"depth": {"k": 3}}).depth.k == 3
    assert config.depth.k is None


@pytest.mark.parametrize("args,needle", [
    (["--set", "geometrik.window_radius=9"], "geometrik"),
    (["--k", "0"], "--k"),
    (["--threads", "-3"], "--threads"),
    (["--workers", "0"], "--workers"),
    (["--set", "mrf.tile_halo=abc"], "mrf.tile_halo"),
    (["--depth-range", "-50", "-40"], "--depth-range"),
    (["--depth-range", "3", "5"], "focal length"),
])
def test_dfd_depth_refuses_bad_options_and_writes_nothing(small_dump, tmp_path, capsys, args,
                                                          needle):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    capsys.readouterr()
    assert run_cli("depth", "-q", store, "--backend", "numpy", *args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not (store / "depth").exists()


@pytest.mark.parametrize("tile,reference_tile,kernels,numpy", [
    (4096, 1024, 4096, 1024), (512, 1024, 512, 512), (0, 1024, 0, 0), (2048, 0, 2048, 0)])
def test_geometric_tile_per_backend(tile, reference_tile, kernels, numpy):
    """The kernels take ``tile``; the NumPy reference at most ``reference_tile`` (0: a chunk)."""
    section = GeometricConfig(tile=tile, reference_tile=reference_tile)
    assert section.tile_for(BackendSpec("opencl")) == kernels
    assert section.tile_for(BackendSpec("taichi")) == kernels
    assert section.tile_for(BackendSpec("numpy")) == numpy

"""Shared fixtures: small rendered dumps and a way to run the CLI in-process."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from kernels.backends import BACKENDS, BackendSpec, get_backend
from kernels.runtime import BackendUnavailable
from pipeline.cli import main
from pipeline.simulate.focus_stack import SimulationSpec, simulate

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def run_cli(*args: str) -> int:
    return main([str(a) for a in args])


def refuse(capsys, *args: object, needles: tuple[str, ...] = ()) -> str:
    """``dfd *args`` exits 2 with one line on stderr (no traceback) that names every needle;
    returns that line."""
    code = run_cli(*args)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


FAST_BACKENDS = tuple(b for b in BACKENDS if b != "numpy")


def start_backend(name: str):
    """Backend ``name``, started; an explicit skip with the reason where it cannot start here."""
    try:
        b = get_backend(BackendSpec(name))
        b.describe()
    except (BackendUnavailable, ImportError) as e:
        pytest.skip(f"{name} cannot start here: {e}")
    return b


@pytest.fixture(params=FAST_BACKENDS, ids=FAST_BACKENDS, scope="module")
def backend(request):
    """Each fast backend that starts here (a module may define its own ``backend``)."""
    return start_backend(request.param)


@pytest.fixture()
def geometric_opencl():
    """:mod:`kernels.geometric.opencl`, started, for tests that change its module constants."""
    pytest.importorskip("pyopencl")
    import kernels.geometric.opencl as gocl

    start_backend("opencl")
    return gocl


def gpu_present() -> bool:
    """Whether any GPU is visible here (an OpenCL GPU device, or an NVIDIA driver)."""
    from benchmarks.common import gpu_devices

    return bool(gpu_devices()) or shutil.which("nvidia-smi") is not None


@pytest.fixture(scope="session")
def small_dump(tmp_path_factory) -> Path:
    """A 9-frame 96×80 gradient stack: small enough for the NumPy reference in seconds."""
    out = tmp_path_factory.mktemp("dumps") / "gradient"
    simulate(SimulationSpec(scene="gradient", texture="gravel", width=96, height=80, frames=9),
             out, quiet=True)
    return out


@pytest.fixture()
def dump_copy(small_dump, tmp_path) -> Path:
    """A private copy of the small dump that a test may damage."""
    dst = tmp_path / "dump"
    shutil.copytree(small_dump, dst)
    return dst


def manifest(dump: Path) -> dict:
    return json.loads((dump / "acquisition.json").read_text())


def write_manifest(dump: Path, m: dict) -> None:
    (dump / "acquisition.json").write_text(json.dumps(m))


def assert_no_unfinished_runs(store: Path) -> None:
    """After a finished command, ``_staging`` holds only the writer lock (and its group)."""
    left = sorted(p.name for p in (store / "_staging").iterdir()) \
        if (store / "_staging").exists() else []
    assert set(left) <= {"lock", "zarr.json"}, left


def staged_tiles(store: Path, stage: str = "depth") -> Path:
    """The ``tiles`` folder of the (one) unfinished run of ``stage``; it may not exist yet."""
    runs = sorted((store / "_staging").glob(f"{stage}-*"))
    return (runs[0] if runs else store / "_staging" / f"{stage}-pending") / "tiles"


def write_frames(folder: Path, frames: list[np.ndarray], pattern: str = "img_{}.tif") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(frames):
        tifffile.imwrite(folder / pattern.format(k), f)

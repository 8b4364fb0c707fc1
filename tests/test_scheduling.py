"""Chunked execution on every scheduler, resume after kill -9, and a worker dying mid-run."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.config import load_pipeline_config
from pipeline.config.sections import ScheduleConfig
from pipeline.scheduling.schedulers import kernel_threads
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.stages.depth import run_depth
from pipeline.store.ingest import ingest
from pipeline.store.layout import StagedOutputs, open_store
from tests.conftest import assert_no_unfinished_runs, staged_tiles

NAMES = ("depth", "confidence", "pairs/delta_sigma", "pairs/confidence")
# Scheduling is what is tested here: the slow reference backend keeps runs long enough to be
# killed mid-way (fast backends are checked tile by tile in test_backend_parity.py).
# Tiles of one store chunk (48 px), and the per-pair arrays kept so they are compared too.
BACKEND = {"depth": {"backend": "numpy"}, "geometric": {"tile": 0, "keep_intermediates": True}}


def _config(**sections: dict) -> dict:
    return load_pipeline_config(overrides={**BACKEND, **sections})


@pytest.fixture(scope="module")
def tiled(tmp_path_factory):
    """A 160×144 stack in 48-px tiles (12 tiles) and its whole-image reference result."""
    root = tmp_path_factory.mktemp("sched")
    dump = root / "dump"
    simulate(SimulationSpec(scene="dome", texture="grass", width=160, height=144, frames=6,
                            seed=5), dump, quiet=True)
    whole = ingest(dump, root / "whole.zarr", quiet=True)
    run_depth(whole, _config(), quiet=True)
    store = ingest(dump, root / "tiled.zarr", tile=48, quiet=True)
    reference = {n: zarr.open_group(whole, mode="r")[n][...] for n in NAMES}
    return store, reference


def _fresh(store: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "s.zarr"
    shutil.copytree(store, copy)
    return copy


def _assert_same(store: Path, reference: dict) -> None:
    g = open_store(store)
    for n in NAMES:
        np.testing.assert_allclose(g[n][...], reference[n], rtol=1e-6, atol=1e-7,
                                   equal_nan=True, err_msg=n)


@pytest.mark.parametrize("scheduler, workers", [("sync", 1), ("threads", 2), ("processes", 2)])
def test_local_schedulers_match_the_whole_image(tiled, tmp_path, scheduler, workers):
    store, reference = tiled
    store = _fresh(store, tmp_path)
    config = _config(schedule={"scheduler": scheduler, "workers": workers})
    summary = run_depth(store, config, quiet=True)
    assert summary["tiles"] == 12  # 3 × 4 tiles of 48 px, cut at the edges
    _assert_same(store, reference)


def test_kernel_threads_never_oversubscribe():
    cores = os.cpu_count() or 1
    assert kernel_threads(ScheduleConfig("threads", workers=2), None) == max(1, cores // 2)
    assert kernel_threads(ScheduleConfig("sync"), None) >= 1
    assert kernel_threads(ScheduleConfig("sync"), 3) == 3
    # threads of one process whose kernel calls take turns share every core
    assert kernel_threads(ScheduleConfig("threads", workers=2), None, serialised=True) == cores
    assert kernel_threads(ScheduleConfig("processes", workers=2), None, serialised=True) == max(
        1, cores // 2)


def test_conflicting_cluster_options_are_refused():
    from pipeline.cli.options import cli_config
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="--scheduler-file"):
        cli_config(None, (), [("schedule", "address", "--address", "tcp://x:1"),
                              ("schedule", "scheduler_file", "--scheduler-file", "f.json")])


def test_float_outputs_are_shuffled_and_read_back_exactly(tiled, tmp_path):
    from pipeline.store.layout import OutputSpec

    store = _fresh(tiled[0], tmp_path)
    staged = StagedOutputs(store, "probe", [OutputSpec("x", (96, 96)),
                                            OutputSpec("n", (96, 96), "uint16", 0)], 48, {}, False)
    rng = np.random.default_rng(3)
    x = rng.normal(0.2, 0.05, (96, 96)).astype(np.float32)
    x[5:9, 7] = np.nan
    n = rng.integers(0, 65535, (96, 96), dtype=np.uint16)
    staged.write_tile((0, 0), (slice(0, 96), slice(0, 96)), {"x": x, "n": n})
    codecs = {name: [type(c).__name__ for c in a.metadata.codecs]
              for name, a in staged._arrays.items()}
    assert codecs == {"x": ["BytesCodec", "BloscCodec"], "n": ["BytesCodec", "ZstdCodec"]}
    np.testing.assert_array_equal(staged._arrays["x"][...], x)  # lossless, NaN included
    np.testing.assert_array_equal(staged._arrays["n"][...], n)
    staged.close()


def test_unaligned_tile_write_is_an_error(tiled, tmp_path):
    from pipeline.store.layout import OutputSpec

    store = _fresh(tiled[0], tmp_path)
    staged = StagedOutputs(store, "probe", [OutputSpec("x", (144, 160))], 48, {}, False)
    with pytest.raises(ValueError, match="aligned"):
        staged.write_tile((0, 0), (slice(0, 40), slice(0, 48)), {"x": np.zeros((40, 48))})


def _depth_cli(store: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", "depth", "-q", str(store),
            "--backend", "numpy", "--set", "geometric.tile=0",
            "--set", "geometric.keep_intermediates=true", *extra]


@pytest.mark.slow
def test_resume_after_kill_recomputes_only_missing_tiles(tiled, tmp_path):
    store, reference = tiled
    store = _fresh(store, tmp_path)
    proc = subprocess.Popen(_depth_cli(store))
    deadline = time.time() + 120
    while time.time() < deadline and len(list(staged_tiles(store).glob("*.done"))) < 5:
        time.sleep(0.05)
    tiles = staged_tiles(store)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = {p.name for p in tiles.glob("*.done")}
    assert 5 <= len(done_before) < 12, "the run should have been killed mid-way"
    assert not (store / "depth").exists()  # nothing looks complete
    (tiles / "stray.done.partial").write_text("junk")

    result = subprocess.run(_depth_cli(store, "--resume"), capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    _assert_same(store, reference)
    assert_no_unfinished_runs(store)


@pytest.mark.cluster
@pytest.mark.slow
def test_local_cluster_survives_a_killed_worker(tiled, tmp_path):
    """A real LocalCluster with two worker processes on loopback; one is killed mid-run."""
    from distributed import LocalCluster

    store, reference = tiled
    store = _fresh(store, tmp_path)
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=None, scheduler_port=0)
    try:
        killed = threading.Event()

        def kill_one_worker() -> None:
            deadline = time.time() + 120
            while time.time() < deadline and len(list(staged_tiles(store).glob("*.done"))) < 3:
                time.sleep(0.05)
            nanny = next(iter(cluster.workers.values()))
            os.kill(nanny.process.process.pid, signal.SIGKILL)
            killed.set()

        killer = threading.Thread(target=kill_one_worker)
        killer.start()
        config = _config(schedule={"scheduler": "distributed",
                                   "address": cluster.scheduler_address})
        run_depth(store, config, quiet=True)
        killer.join()
        assert killed.is_set()
        _assert_same(store, reference)
    finally:
        cluster.close()


def test_two_runs_on_one_store_are_refused(tiled, tmp_path):
    """The second writer exits 2 naming the first (one lock per store, every stage)."""
    from pipeline.errors import InputError
    from pipeline.store.layout import OutputSpec

    store = _fresh(tiled[0], tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(store), "dfd depth"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        for stage in ("depth", "aif"):
            with pytest.raises(InputError, match=rf"`dfd depth` \(pid {holder.pid}"):
                StagedOutputs(store, stage, [OutputSpec("x", (144, 160))], 48, {}, False)
    finally:
        holder.kill()
        holder.wait()
    StagedOutputs(store, "depth", [OutputSpec("x", (144, 160))], 48, {}, False).close()


HOLD_LOCK = """
import sys, time
from pipeline.store.layout import writing
with writing(sys.argv[1], sys.argv[2]):
    print("locked", flush=True)
    time.sleep(600)
"""

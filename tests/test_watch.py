"""``dfd ingest --watch`` follows an acquisition that is still being written."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.store.layout import open_store

WRITER = r"""
import shutil, sys, time
from pathlib import Path
src, dst = Path(sys.argv[1]), Path(sys.argv[2])
dst.mkdir(parents=True, exist_ok=True)
shutil.copy(src / "acquisition.json", dst / "acquisition.json")
frames = sorted(src.glob("frame_*.tif"))
for k, f in enumerate(frames):
    data = f.read_bytes()
    if k % 3 == 1:                      # slow: written in pieces with pauses
        with open(dst / f.name, "wb") as out:
            for i in range(0, len(data), len(data) // 4 + 1):
                out.write(data[i:i + len(data) // 4 + 1]); out.flush(); time.sleep(0.15)
    elif k % 3 == 2:                    # renamed into place
        (dst / (f.name + ".tmp")).write_bytes(data)
        (dst / (f.name + ".tmp")).rename(dst / f.name)
    else:
        (dst / f.name).write_bytes(data)
    time.sleep(0.1)
"""


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def test_watch_follows_a_live_acquisition(small_dump, tmp_path):
    live, store = tmp_path / "live", tmp_path / "s.zarr"
    watcher = subprocess.Popen(_cli("ingest", "-q", "--watch", "--settle", "0.4",
                                    "--timeout", "60", str(live), str(store)))
    time.sleep(0.3)
    subprocess.run([sys.executable, "-c", WRITER, str(small_dump), str(live)], check=True)
    assert watcher.wait(timeout=60) == 0
    g = open_store(store)
    import tifffile

    for k in range(9):
        np.testing.assert_array_equal(g["frames"][k],
                                      tifffile.imread(small_dump / f"frame_{k:03d}.tif"))


def test_interrupted_watch_keeps_a_consistent_store(small_dump, tmp_path):
    live, store = tmp_path / "live", tmp_path / "s.zarr"
    live.mkdir()
    shutil.copy(small_dump / "acquisition.json", live)
    for k in range(4):
        shutil.copy(small_dump / f"frame_{k:03d}.tif", live)
    watcher = subprocess.Popen(_cli("ingest", "-q", "--watch", "--settle", "0.2",
                                    str(live), str(store)))
    deadline = time.time() + 30
    while time.time() < deadline and not (tmp_path / "s.zarr.partial").exists():
        time.sleep(0.1)
    time.sleep(2.0)  # let it take the four frames
    watcher.send_signal(signal.SIGINT)
    assert watcher.wait(timeout=30) == 130
    g = open_store(store)
    meta = g.attrs["dfd"]
    assert meta["acquisition_incomplete"] == {"frames_received": 4, "frames_expected": 9}
    assert g["frames"].shape[0] == 4 and len(meta["manifest"]["frames"]) == 4
    assert not Path(str(store) + ".partial").exists()
    json.dumps(meta)  # attributes stay plain JSON

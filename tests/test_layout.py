"""The shape of the code base: no import circles, no benchmark code in the product packages,
and a wheel that carries its presets and kernel sources."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CYCLES = ROOT.parent / "shared" / "tools" / "import_cycles.py"


def test_no_import_circles():
    if not CYCLES.exists():
        pytest.skip(f"{CYCLES} is not here (../shared is missing)")
    proc = subprocess.run([sys.executable, str(CYCLES), "pipeline", "kernels", "benchmarks"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout


def test_product_packages_hold_no_benchmark_code():
    """Only the ``dfd bench`` command reaches into ``benchmarks``."""
    command = ROOT / "pipeline" / "cli" / "bench.py"
    for package in ("pipeline", "kernels"):
        for path in (ROOT / package).rglob("*.py"):
            if path == command:
                continue
            text = path.read_text()
            assert "import benchmarks" not in text and "from benchmarks" not in text, path
            assert "bench" not in path.stem and "baseline" not in path.stem, path


@pytest.mark.slow
def test_the_wheel_has_the_presets_and_kernel_sources(tmp_path):
    """Built from a copy of the sources, so the build leaves nothing in the checkout."""
    src = tmp_path / "src"
    for name in ("pipeline", "kernels", "benchmarks", "configs"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(ROOT / name, src / name)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                           str(tmp_path), str(src)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = tmp_path.glob("dfd-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for preset in (ROOT / "configs").rglob("*.toml"):
        assert f"pipeline/configs/{preset.relative_to(ROOT / 'configs')}" in names, preset
    for source in (ROOT / "kernels").rglob("*.cl"):
        assert str(source.relative_to(ROOT)) in names, source
    for package in (ROOT / "pipeline", ROOT / "kernels"):
        for init in package.rglob("__init__.py"):
            assert str(init.relative_to(ROOT)) in names, init

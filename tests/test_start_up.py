"""``dfd depth`` starts without the libraries only other commands need: SciPy's submodules
(``scipy.ndimage`` alone takes about 0.2 s to import), Dask (0.1 s; the default ``sync``
schedule runs without it) and OpenCV (0.07 s). Modules import them where they are used
(``scipy.ndimage.x`` through the lazy ``scipy`` package, ``import dask`` in the Dask scheduler,
``cv2`` through :class:`kernels.lazy_import.LazyModule`: until first use nothing of OpenCV is
loaded, and ``cv2.data`` is one of the submodules its import brings)."""

from __future__ import annotations

import subprocess
import sys

DEPTH_PATH = ("pipeline.cli.app", "pipeline.stages.depth", "pipeline.methods.geometric",
              "kernels.geometric.opencl", "kernels.noise")
HEAVY = ("scipy.ndimage", "scipy.sparse", "scipy.fft", "scipy.special", "scipy.linalg", "dask",
         "cv2.data")


def test_the_depth_command_imports_no_heavy_library():
    code = (f"import sys\nfor m in {DEPTH_PATH!r}: __import__(m)\n"
            f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.split() == [], f"imported at start-up: {out.stdout.strip()}"

"""Structured-light depth from defocus (seed 002): per-stripe Gaussian PSF fits of projected
stripes, fused over phase shifts. ``reference`` is the NumPy specification; ``opencl`` and
``taichi`` run its per-profile fit (``fit_stripes``)."""

"""The geometric-constraint Δσ search (Ban et al. 2022, §2.2).

``reference`` is the NumPy specification; ``plan`` is the work plan the fast backends share;
``opencl`` (with ``geometric.cl``) and ``taichi`` are the fast backends.
"""

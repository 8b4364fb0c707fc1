"""The MRF method (Ban et al. 2022, §2.1).

``reference`` is the NumPy specification (model, optimisers, post-steps); ``opencl`` (with
``mrf.cl``) and ``taichi`` run the optimisers' half-sweeps.
"""

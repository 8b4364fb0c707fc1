"""Single-image defocus maps (seed 001, after Zhuo & Sim 2011).

``reference`` is the NumPy specification (edge blur by the re-blur gradient ratio, Canny edges,
the guided-filter clean-up, confidence, the top-level :func:`reference.defocus_map`);
``segmentation`` (Felzenszwalb-Huttenlocher, L0 smoothing) and ``propagation`` (per-segment
mean, Zhuo & Sim's matting Laplacian) are the non-local stages every backend shares;
``opencl`` (with ``defocus_map.cl``) and ``taichi`` run the per-pixel stages; ``metrics``
scores a blur map against ground truth.
"""

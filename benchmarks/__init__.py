"""Benchmarks: speed against plain baselines, accuracy against ground truth.

Not part of the product packages (``pipeline``, ``kernels``); ``dfd bench`` calls into it.
"""

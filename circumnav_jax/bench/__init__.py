"""Benchmarks (``circumnav bench``): ratios against baselines run in the same process.

* ``filters``: the relative filters against the NumPy oracle, filterpy and a constant-H KF;
* ``closed_loop``: the closed loop's trial-steps per second, memory, and the tuner's gradient cost.
"""

"""The NumPy oracles: loop-per-trial code written straight from the paper's equations, against
which the JAX code is checked (float64, tight tolerances), and the benchmarks' baselines.

* ``numpy_filters``: the relative filters, RLS and DKF variants;
* ``numpy_world``: the closed loop's world (truth and raw sensors), vectorised over trials,
  shared by the two loops below;
* ``numpy_loop``: the closed loop, one trial at a time;
* ``numpy_batched_loop``: the closed loop vectorised over trials in NumPy (and with filterpy).
"""

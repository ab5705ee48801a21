"""Experiments over the simulator, none of which knows a study (each receives a study adapter).

* ``montecarlo``: compile and run M trials in chunks, ``fold_in(key, t)`` per trial;
* ``metrics``: RMSE, NEES/NIS, confidence intervals, paired statistics;
* ``sweep_grid``, ``sweep``: grids of array parameters into a resumable xarray/Zarr store;
* ``tuning`` and its parts: gradient-based gain tuning (optax) of a tuning problem;
* ``jax_setup``: x64 and host devices, for entry points.
"""

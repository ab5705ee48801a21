"""Numerics shared by every layer: nothing here knows a filter, a quadrotor or a study.

* ``smallmat``: closed-form 2x2/4x4 algebra on flat leaves (inverses, symmetric products);
* ``vecmath``: polynomial sin/cos/log that vectorise on CPU (XLA's float64 libm calls do not);
* ``adjoint``: cotangent barriers for reverse mode;
* ``random_streams``: counter-based random streams (same numbers whatever the batching);
* ``angles``: the one angle-wrapping function (JAX and NumPy);
* ``tree_paths``: get/replace a field path in nested NamedTuples;
* ``provenance``: the git commit results are stamped with.
"""

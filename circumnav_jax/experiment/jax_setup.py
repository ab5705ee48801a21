"""JAX set-up at entry points (the CLI, runnable scripts; never on import of the library).

:func:`configure`: float64 unless ``float32``; on CPU each core is exposed as a JAX host
device so Monte-Carlo chunks are split over all cores (override with
``CIRCUMNAV_CPU_DEVICES=n``, or set ``XLA_FLAGS`` yourself). Call it before JAX starts its
backend (before the first computation).
"""

from __future__ import annotations

import os

__all__ = ["configure"]


def configure(float32: bool = False) -> None:
    """Enable x64 (unless ``float32``) and one JAX host device per CPU core."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = int(os.environ.get("CIRCUMNAV_CPU_DEVICES", os.cpu_count() or 1))
        os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()
    import jax

    jax.config.update("jax_enable_x64", not float32)

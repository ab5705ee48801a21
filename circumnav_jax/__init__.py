"""circumnav-jax: cooperative circumnavigation of a moving target by quadrotors with onboard sensing.

Importing the package is cheap and changes no global JAX configuration: x64 is enabled by
the entry points (CLI, studies), never on import. Submodules are loaded on first use.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_SUBMODULES = (
    "scenario", "smallmat", "dynamics", "sensors", "uwb_preprocessing", "relative_kf", "rls",
    "relative_filters", "simulation", "montecarlo", "metrics", "numpy_reference", "bench", "cli",
    "stereo", "visibility", "event_triggered_dkf", "centralized_kf", "open_loop_simulation",
    "cooperative_estimation", "formation_control", "closed_loop", "numpy_reference_loop",
    "random_streams", "numpy_batched_loop", "bench_closed_loop", "sweep", "studies", "tuning",
    "detection_input", "miluv", "ulog", "agent_step", "export", "sitl", "sitl_world",
)


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

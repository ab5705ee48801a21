"""The relative-localization filters by name, and running one over a measurement sequence.

Names are the keys the studies, CLI and JSON use: ``rls``, ``kf``, ``modified_kf``,
``bias_compensated_kf``.
"""

from __future__ import annotations

from typing import Callable

import jax

from .relative_kf import RelativeFilter, bias_compensated_kf, classical_kf, modified_kf
from .rls import rls

__all__ = ["FILTERS", "METHODS", "make_filter", "run_filter"]

FILTERS: dict[str, Callable[..., RelativeFilter]] = {
    "rls": rls,
    "kf": classical_kf,
    "modified_kf": modified_kf,
    "bias_compensated_kf": bias_compensated_kf,
}
METHODS = tuple(FILTERS)


def make_filter(name: str, dt: float) -> RelativeFilter:
    try:
        return FILTERS[name](dt)
    except KeyError:
        raise ValueError(f"unknown relative filter {name!r}; choose from {list(FILTERS)}") from None


def run_filter(filt: RelativeFilter, params, inputs, record: Callable | None = None, extra=None):
    """Scan ``filt.step`` over inputs with a leading time axis (one trial, unbatched).

    Args:
      filt: an (init, step) pair.
      params: RelFilterParams.
      inputs: RelInputs with leading time axis T.
      record: optional ``record(state, info, extra_k) -> pytree`` reduced per step, so that
        only what is needed leaves the loop (default: the state and info).
      extra: optional pytree with leading axis T passed to ``record`` (e.g. truth).
    Returns:
      (final_state, stacked records).
    """
    if record is None:
        record = lambda s, i, e: (s, i)  # noqa: E731

    def body(state, xs):
        inp, ex = xs
        state, info = filt.step(state, inp, params)
        return state, record(state, info, ex)

    return jax.lax.scan(body, filt.init(params), (inputs, extra))

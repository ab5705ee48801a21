"""The relative-localization filters by name, and running one over a measurement sequence.

Names are the keys the studies, CLI and JSON use: ``rls``, ``kf``, ``modified_kf``,
``bias_compensated_kf``; the VIO-clock forms (a range at any rate:
:mod:`~circumnav_jax.estimation.vio_clock_kf`) add ``range_ekf``.
"""

from __future__ import annotations

from typing import Callable

import jax

from circumnav_jax.estimation.relative_kf import RelativeFilter, bias_compensated_kf, classical_kf, modified_kf
from circumnav_jax.estimation.range_ekf import range_ekf
from circumnav_jax.estimation.rls import rls
from circumnav_jax.estimation.vio_clock_kf import EventFilter, event_bias_compensated_kf, event_kf, event_modified_kf
from circumnav_jax.estimation.vio_clock_rls import event_rls

__all__ = ["FILTERS", "METHODS", "EVENT_FILTERS", "EVENT_METHODS", "make_filter", "make_event_filter", "run_filter",
           "run_filter_batch"]

FILTERS: dict[str, Callable[..., RelativeFilter]] = {
    "rls": rls,
    "kf": classical_kf,
    "modified_kf": modified_kf,
    "bias_compensated_kf": bias_compensated_kf,
}
METHODS = tuple(FILTERS)

EVENT_FILTERS: dict[str, Callable[[], EventFilter]] = {
    "rls": event_rls,
    "kf": event_kf,
    "modified_kf": event_modified_kf,
    "bias_compensated_kf": event_bias_compensated_kf,
    "range_ekf": range_ekf,
}
EVENT_METHODS = tuple(EVENT_FILTERS)


def make_filter(name: str, dt: float) -> RelativeFilter:
    """The filter ``FILTERS[name](dt)``.

    Args:
      name: one of :data:`METHODS` (``rls``, ``kf``, ``modified_kf``, ``bias_compensated_kf``).
      dt: filter period (s), a Python float.
    Returns:
      :class:`~circumnav_jax.estimation.relative_kf.RelativeFilter`.
    Raises:
      ValueError: unknown name.
    """
    try:
        return FILTERS[name](dt)
    except KeyError:
        raise ValueError(f"unknown relative filter {name!r}; choose from {list(FILTERS)}") from None


def make_event_filter(name: str) -> EventFilter:
    """The VIO-clock filter ``EVENT_FILTERS[name]()`` (one of :data:`EVENT_METHODS`).

    Raises:
      ValueError: unknown name.
    """
    try:
        return EVENT_FILTERS[name]()
    except KeyError:
        raise ValueError(f"unknown VIO-clock filter {name!r}; choose from {list(EVENT_FILTERS)}") from None


def run_filter(filt: RelativeFilter, params, inputs, record: Callable | None = None, extra=None):
    """Scan ``filt.step`` over inputs with a leading time axis (one trial, unbatched).

    Args:
      filt: an (init, step) pair.
      params: RelFilterParams.
      inputs: RelInputs with leading time axis T (d (T,) m, delta (T, 2) m, u_prev (T, 2) m/s^2).
      record: optional ``record(state, info, extra_k) -> pytree`` reduced per step, so that
        only what is needed leaves the loop (default: the state and info).
      extra: optional pytree with leading axis T passed to ``record`` (e.g. truth).
    Returns:
      (final_state, stacked records).
      The records have a leading axis T (default: the states, e.g. x (T, 4), and the infos).
    """
    if record is None:
        record = lambda s, i, e: (s, i)  # noqa: E731

    def body(state, xs):
        inp, ex = xs
        state, info = filt.step(state, inp, params)
        return state, record(state, info, ex)

    return jax.lax.scan(body, filt.init(params), (inputs, extra))


def run_filter_batch(filt: RelativeFilter, params, inputs, record: Callable | None = None, extra=None):
    """Many trials at once with *time-major* inputs (leading axes T, B).

    The same numbers as ``vmap(run_filter)`` over trials, computed faster on CPU: the scan
    runs over time, each step reads contiguous rows of the inputs, and filters that have a
    structure-of-arrays form (:class:`~circumnav_jax.estimation.relative_kf.FlatOps`) carry their state
    as tuples of (B,) arrays, never stacked into (B, 4, 4) inside the loop. Use it for
    precomputed input sequences (benchmarks, replays).

    Args:
      filt: an (init, step) pair; its ``flat`` form is used when present.
      params: RelFilterParams, shared by all trials.
      inputs: RelInputs with leading axes (T, B) (d (T, B) m, delta (T, B, 2) m,
        u_prev (T, B, 2) m/s^2).
      record: ``record(state, info, extra_t) -> pytree`` on the whole batch at one step
        (state is a batched RelState; only what ``record`` uses is computed).
        Default: the state and the info. State leaves have a leading B (x (B, 4)); the info
        fields too (innovation (B, 3); (B, 1) for RLS).
      extra: optional pytree with leading time axis T (e.g. (T, B) + ... truth) passed to ``record``.
    Returns:
      (final batched state, stacked records with leading axis T).
    """
    if record is None:
        record = lambda s, i, e: (s, i)  # noqa: E731
    n = jax.tree_util.tree_leaves(inputs)[0].shape[1]
    init = jax.vmap(lambda _: filt.init(params))(jax.numpy.arange(n))
    if filt.flat is not None:
        ops = filt.flat
        flat_inputs = ops.flatten_inputs(inputs)

        def body(flat, xs):
            inp, ex = xs
            flat, info = ops.step(flat, inp, params)
            return flat, record(ops.unflatten_state(flat), info, ex)

        flat, recs = jax.lax.scan(body, ops.flatten_state(init), (flat_inputs, extra))
        return ops.unflatten_state(flat), recs

    step = jax.vmap(filt.step, in_axes=(0, 0, None))

    def body(state, xs):
        inp, ex = xs
        state, info = step(state, inp, params)
        return state, record(state, info, ex)

    return jax.lax.scan(body, init, (inputs, extra))

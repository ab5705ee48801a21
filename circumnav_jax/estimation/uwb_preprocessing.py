"""Algorithm 1 of the paper: UWB range preprocessing (3-sigma gate, EWM, downsample).

For each raw sample d^uwb_n (200 Hz by default):
  if |d^uwb_n - d_{n-1}| <= 3 sigma*_uwb:  d_n = beta d_{n-1} + (1 - beta) d^uwb_n   (Line 4)
  else:                                    d_n = d_{n-1}                            (Line 5)
and at the end of each filter period the kept value is the range d_ij,k (eq:uwb_distance).

Two additions the paper does not have, both flagged in the info:
* reset: after ``reset_after`` consecutive rejections the gate re-opens on the raw sample
  (DESIGN pitfall 8: after a long NLOS spell the held value can be far from the true range
  and every later sample would be rejected forever);
* a non-finite raw sample (lost packet) is skipped: the kept value is held and the
  rejection count is unchanged. Before the first finite sample the output is NaN, which
  the relative filters treat as "no range" (prediction only).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


__all__ = ["UwbParams", "UwbState", "UwbInfo", "init", "sample_step", "filter_period"]


class UwbParams(NamedTuple):
    """Algorithm 1 parameters: sigma*_uwb (gate is 3 sigma) and the EWM weight beta.

    Attributes (alg:preprocessing_uwb; scalars, or arrays broadcast with the state):
      sigma_star: () sigma*_uwb, the standard deviation of a raw range (m); the gate is 3 sigma*_uwb.
      beta: () EWM weight beta of the previous kept value, in [0, 1) (dimensionless).
    """

    sigma_star: float | np.ndarray = 0.10
    beta: float | np.ndarray = 0.9


class UwbState(NamedTuple):
    """d: last kept (smoothed) range, NaN before the first sample; n_rejected: consecutive rejections.

    Attributes (one link: shape (); a set of links or a batch: any shape S, e.g. (L,) or (M,)):
      d: S, the last kept (smoothed) range d_{n-1} (m), NaN before the first finite sample.
      n_rejected: S int32, consecutive gate rejections (reset to 0 on acceptance or reset).
    """

    d: jnp.ndarray
    n_rejected: jnp.ndarray


class UwbInfo(NamedTuple):
    """Counts over the samples of one call: accepted (EWM ran), rejected (held), resets, missing (non-finite).

    Attributes (int32, of the state's (broadcast) shape S; 0 or 1 from :func:`sample_step`,
    sums over the period from :func:`filter_period`):
      accepted: samples that passed the gate (or were the first), EWM (Line 4) ran.
      rejected: samples outside the gate, value held (Line 5).
      resets: rejections that re-opened the gate on the raw sample (``reset_after`` reached).
      missing: non-finite raw samples (skipped).
    """

    accepted: jnp.ndarray
    rejected: jnp.ndarray
    resets: jnp.ndarray
    missing: jnp.ndarray


def init(dtype=jnp.float64) -> UwbState:
    """The state before the first sample, for one link.

    Args:
      dtype: floating dtype of the range.
    Returns:
      :class:`UwbState` with d () NaN of ``dtype`` and n_rejected () int32 0 (broadcast it
      to (L,) etc. for several links).
    """
    return UwbState(d=jnp.full((), jnp.nan, dtype), n_rejected=jnp.zeros((), jnp.int32))


def sample_step(state: UwbState, d_raw, params: UwbParams, reset_after: int):
    """One raw sample through Lines 3-5 of Algorithm 1 (plus reset and missing handling).

    alg:preprocessing_uwb: accept if |d^uwb_n - d_{n-1}| <= 3 sigma*_uwb (or no kept value
    yet), then d_n = beta d_{n-1} + (1 - beta) d^uwb_n; else hold d_{n-1}.

    Args:
      state: :class:`UwbState` (d and n_rejected of any shape S).
      d_raw: raw range d^uwb_n (m), broadcast with S (cast to ``state.d``'s dtype);
        NaN/inf: a missing sample.
      params: :class:`UwbParams` (sigma_star, beta: scalars or broadcast with S).
      reset_after: consecutive rejections after which the gate re-opens (int, or an int
        array broadcast with S).
    Returns:
      (:class:`UwbState` after the sample, :class:`UwbInfo` with 0/1 counts), all of the
      broadcast shape of S and ``d_raw``.
    """
    d_raw = jnp.asarray(d_raw, state.d.dtype)
    finite = jnp.isfinite(d_raw)
    first = ~jnp.isfinite(state.d)
    raw_s = jnp.where(finite, d_raw, 0.0)
    prev_s = jnp.where(first, raw_s, state.d)
    gate = jnp.abs(raw_s - prev_s) <= 3.0 * params.sigma_star
    ewm = params.beta * prev_s + (1.0 - params.beta) * raw_s
    accept = finite & (gate | first)
    reject = finite & ~accept
    n_rej = jnp.where(reject, state.n_rejected + 1, jnp.where(accept, 0, state.n_rejected))
    reset = reject & (n_rej >= reset_after)
    d_new = jnp.where(accept, jnp.where(first, raw_s, ewm), state.d)
    d_new = jnp.where(reset, raw_s, d_new)
    n_rej = jnp.where(reset, 0, n_rej).astype(jnp.int32)
    info = UwbInfo(accept.astype(jnp.int32), reject.astype(jnp.int32), reset.astype(jnp.int32),
                   (~finite).astype(jnp.int32))
    return UwbState(d_new, n_rej), info


def filter_period(state: UwbState, d_raw, params: UwbParams, reset_after: int):
    """All raw samples of one filter period (the last axis of ``d_raw``), then downsample.

    Returns (state, d_k, info) where d_k is the kept value after the period's last sample
    (Line 6-7: n dt_uwb = k dt) and info sums the per-sample counts.

    The samples are scanned (``lax.scan``) over the *leading* axis of ``d_raw``; for the
    usual 1-D ``d_raw`` of one link that is also its last axis.

    Args:
      state: :class:`UwbState` at the start of the period (fields of shape S, () for one link).
      d_raw: (R,) + S raw ranges of the period (m), R = dt / dt_uwb samples (e.g. 20 at
        200 Hz and dt = 0.1 s); NaN/inf: missing samples.
      params: :class:`UwbParams`.
      reset_after: consecutive rejections after which the gate re-opens (int).
    Returns:
      (:class:`UwbState` after the last sample; d_k: S, the range d_ij,k of eq:uwb_distance
      (m, NaN before the first finite sample); :class:`UwbInfo` with fields S, summed over
      the R samples).
    """

    def body(s, r):
        return sample_step(s, r, params, reset_after)

    state, infos = jax.lax.scan(body, state, d_raw, unroll=True)
    info = jax.tree_util.tree_map(lambda v: jnp.sum(v, axis=0), infos)
    return state, state.d, info

"""Consistency of the dkf-occlusion study's target filters: time-pooled ANEES with CIs over
trials, and per-instant ANEES coverage (:mod:`circumnav_jax.experiment.metrics`).

The position NEES (2 dof) of each filter is summarised in three phases: ``all`` steps
after the burn-in, the steps on which the quadrotor itself sees the target (``visible``)
and those on which it does not (``occluded``). Visibility is known to every filter at the
step, so a consistent filter's NEES is chi2(2) given the phase too.

* Pooled: the trial is the independent unit. The two quadrotors of one trial watch the
  same target and exchange estimates, and a filter's error persists over many steps, so
  the N T NEES values of a trial are not independent and chi2(M N T 2)/(M N T) bounds
  would be far too narrow (metrics module docstring). :func:`metrics.pooled_anees` takes
  each trial's NEES sum and count over the phase (both quadrotors) and gives the ratio
  estimate (the study's ANEES) with a t interval over the M trials; a filter is called
  consistent only when 2 lies inside it, "optimistic" when the interval is above 2 (the
  filter thinks it is better than it is), "pessimistic" when below.
* Per instant: quadrotor i's NEES at one recorded instant over the M trials is M i.i.d.
  chi2(2) values for a consistent filter, so M ANEES_k ~ chi2(2 M): bounds
  chi2(2 M)/M, valid at each instant (``anees_bounds``). The coverage is the share of the
  recorded instants after the burn-in inside them (expected 0.95), with its binomial
  tolerance on an effective number of instants (:func:`metrics.instant_coverage`). For a
  phase, instant k uses the trials in that phase at k and only instants where at least
  half the trials are (the occlusions come at about the same times in every trial).
"""

from __future__ import annotations

import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.studies.dkf_occlusion.setup import ALL

__all__ = ["DOF", "PHASES", "first_recorded_after", "summary"]

DOF = 2

PHASES = ("all", "visible", "occluded")

_SUMS = {"all": ("nees_sum", "n_after"), "visible": ("nees_vis", "n_vis"), "occluded": ("nees_occ", "n_occ")}


def first_recorded_after(burn_in_steps: int, record_every: int) -> int:
    """Index of the first recorded instant after the burn-in: instant j is step (j + 1) every
    (1-based, as per_trial's ``after``), so j >= burn_in_steps // every."""
    return int(burn_in_steps) // int(record_every)


def _coverage(nees_t, vis_t, phase, trials):
    """Per-quadrotor :func:`metrics.instant_coverage` of one phase."""
    out = []
    for i in range(nees_t.shape[2]):
        mask = None if phase == "all" else (vis_t[:, :, i] if phase == "visible" else ~vis_t[:, :, i])
        c = metrics.instant_coverage(nees_t[:, :, i], DOF, mask=mask, min_trials=1 if mask is None else -(-trials // 2))
        out.append(c)
    return out


def summary(res: dict, burn_in_steps: int, record_every: int) -> dict:
    """``consistency`` {method: {phase: pooled_anees dict}}, ``instant_coverage`` {method:
    {phase: [per-quadrotor instant_coverage dict]}}, ``anees_ci`` and ``consistent`` (all
    steps) and the per-instant ``anees_bounds`` of the run ``res`` (run_trials of per_trial)."""
    dg = res["diag"]
    trials = int(dg["n_after"].shape[0])
    j0 = first_recorded_after(burn_in_steps, record_every)
    vis_t = np.asarray(dg["visible_t"], bool)[:, j0:]
    cons, cov = {}, {}
    for m in ALL:
        r = res[m]
        cons[m] = {ph: metrics.pooled_anees(r[a].sum(1), dg[n].sum(1), DOF) for ph, (a, n) in _SUMS.items()}
        nees_t = np.asarray(r["nees_t"], np.float64)[:, j0:]
        cov[m] = {ph: _coverage(nees_t, vis_t, ph, trials) for ph in PHASES}
    return {
        "consistency": cons,
        "instant_coverage": cov,
        "anees_ci": {m: cons[m]["all"]["ci"] for m in ALL},
        "anees_verdict": {m: cons[m]["all"]["verdict"] for m in ALL},
        "consistent": {m: cons[m]["all"]["verdict"] == "consistent" for m in ALL},
        "anees_bounds": list(metrics.chi2_mean_bounds(DOF, trials)),
    }

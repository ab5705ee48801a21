"""Tests of the VIO-clock relative filters (vio_clock_kf.py, vio_clock_rls.py, range_ekf.py),
the range initialisation (range_initialisation.py) and their registry (filter_registry.py).

Inputs are cheap NumPy pairs built here: a relative position that follows the filters'
own discrete motion model (p_k = p_{k-1} + dt_k v_{k-1}, v_k = v_{k-1} + dt_k u_{k-1},
so the VIO displacement delta_k = p_k - p_{k-1} and xi_k = delta_k + dt_k^2 u_{k-1} = dt_k v_k
are exact) on an elliptical orbit that spans 2-D, and ranges at random steps (1 in 5 to
1 in 30, NaN otherwise). Float64 comes from tests/conftest.py (session fixture), so no
JAX array is created at import.

Every sequence has the same length T (one compile per filter for the whole file): the
filters are run with ``run_started`` under ``jax.jit`` (a ``lax.scan`` over the steps).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from circumnav_jax.estimation import filter_registry as rf
from circumnav_jax.estimation.range_initialisation import InitParams, grid_posterior, run_started, start_inputs
from circumnav_jax.estimation.relative_kf import STATUS_NO_PREVIOUS_RANGE, STATUS_NONFINITE_INPUT, STATUS_OK, RelFilterParams, RelInputs
from circumnav_jax.estimation.vio_clock_kf import STATUS_GATED, EventInputs, EventParams

T = 600  # VIO steps of every sequence (60 s at the nominal 0.1 s)
PERIOD = 0.1
KF_NAMES = ("kf", "modified_kf", "bias_compensated_kf")
LAG_NAMES = ("kf", "modified_kf")  # the paper's y: one VIO step of lag
EXACT_NAMES = ("bias_compensated_kf", "rls", "range_ekf")  # exact geometry: no lag
CHAIN_NAMES = KF_NAMES + ("rls",)  # the filters that difference consecutive ranges

# Noises for noise-free (or nearly) inputs: small Q, small Sigma* and Sigma_delta (the
# bias-compensated KF subtracts tr(Sigma_delta n)/2 from y, a bias when the VIO is exact).
CLEAN_REL = RelFilterParams(q=np.array([1e-6, 1e-6, 1e-4, 1e-4]), sigma_star=np.array([1e-3, 1e-6, 1e-6]),
                            sigma_delta=np.array([1e-6, 1e-6]))


# --------------------------------------------------------------------------- helpers


def _params(**kw) -> EventParams:
    """EventParams with every leaf a float64 array (one jit signature for all tests)."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), EventParams(**kw))


def orbit(rng, dt, c=(3.0, 1.0), amp=1.5, period=20.0):
    """(p (T, 2), delta (T, 2), u_prev (T, 2), dt (T,)) of a pair on an ellipse around c.

    The discrete model of the filters (module docstring) with u_{k-1} = -w^2 (p_k - c)
    (symplectic Euler: the orbit neither grows nor shrinks); ||p|| >= 1.6 m throughout.
    """
    dt = np.broadcast_to(np.asarray(dt, float), (T,)).copy()
    w = 2 * np.pi / period
    c = np.asarray(c)
    ph = rng.uniform(0, 2 * np.pi)
    p = np.zeros((T + 1, 2))
    v = np.zeros((T + 1, 2))
    u = np.zeros((T, 2))
    p[0] = c + amp * np.array([np.cos(ph), np.sin(ph)])
    v[0] = amp * w * np.array([-np.sin(ph), np.cos(ph)])
    for k in range(T):
        p[k + 1] = p[k] + dt[k] * v[k]
        u[k] = -w * w * (p[k + 1] - c)
        v[k + 1] = v[k] + dt[k] * u[k]
    return p[1:], p[1:] - p[:-1], u, dt


def range_steps(rng, lo=5, hi=30):
    """Steps with a range: gaps drawn uniformly in [lo, hi] VIO steps."""
    idx = np.cumsum(rng.integers(lo, hi + 1, T))
    return idx[idx < T]


def pair(seed, irregular_dt=True):
    """(rng, p, delta, u, dt, idx) of one synthetic pair; dt in [0.05, 0.2] s if irregular."""
    rng = np.random.default_rng(seed)
    dt = rng.uniform(0.05, 0.2, T) if irregular_dt else PERIOD
    p, delta, u, dt = orbit(rng, dt)
    return rng, p, delta, u, dt, range_steps(rng)


def ranges(p, idx, lever=None, noise=0.0, rng=None):
    d = np.full(T, np.nan)
    g = p[idx] if lever is None else p[idx] + lever[idx]
    d[idx] = np.linalg.norm(g, axis=1)
    if noise:
        d[idx] += noise * rng.standard_normal(len(idx))
    return d


def start_near(p, offset=(0.3, -0.2), var=0.1):
    """run_started's (start, p0, P0): started after step 0 at the truth + offset, P_pp = var I."""
    start = np.zeros(T, bool)
    start[0] = True
    p0 = np.zeros((T, 2))
    p0[0] = p[0] + np.asarray(offset)
    P0 = np.zeros((T, 2, 2))
    P0[0] = var * np.eye(2)
    return start, p0, P0


def no_start():
    return np.zeros(T, bool), np.zeros((T, 2)), np.zeros((T, 2, 2))


@functools.lru_cache(maxsize=None)
def _runner(name):
    filt = rf.make_event_filter(name)
    return jax.jit(lambda params, inputs, start, p0, P0: run_started(filt, params, inputs, start, p0, P0))


def run(name, params, inputs, start=None):
    """(x (T, 4), P (T, 4, 4), info, started) as NumPy, the filter started by ``start``."""
    start = no_start() if start is None else start
    x, P, info, started = _runner(name)(params, inputs, *start)
    return np.asarray(x), np.asarray(P), jax.tree_util.tree_map(np.asarray, info), np.asarray(started)


def pos_err(x, p):
    return np.linalg.norm(x[:, :2] - p, axis=1)


# --------------------------------------------------------------------------- 1. the paper's fixed rate


@functools.lru_cache(maxsize=None)
def _old_runner(name):
    filt = rf.make_filter(name, PERIOD)

    def go(rel, inputs):
        _, (s, _) = rf.run_filter(filt, rel, inputs)
        return s.x, s.P

    return jax.jit(go)


@pytest.mark.parametrize("name", ("kf", "modified_kf", "bias_compensated_kf", "rls"))
def test_fixed_rate_reduces_to_the_paper_filters(name):
    """A range every step, dt = period = 0.1, no lever arm, sigma_range = 0: the VIO-clock
    filter is the fixed-rate filter of relative_kf / rls. Random-walk relative position,
    noisy ranges (0.03 m) and VIO (2e-4 m^2), random u, the default RelFilterParams, T = 600
    steps (>= the 200 asked). Tolerance 1e-10 relative to each array's largest entry: the
    two differ only by rounding (the classical y is written differently; RLS forms
    a = (s + delta) - s instead of delta); measured ~1e-15 for the KFs."""
    rng = np.random.default_rng(7)
    step = 0.05 * rng.standard_normal((T, 2))
    p = np.array([3.0, 2.0]) + np.cumsum(step, 0)
    d = np.linalg.norm(p, axis=1) + 0.03 * rng.standard_normal(T)
    delta = step + np.sqrt(2e-4) * rng.standard_normal((T, 2))
    u = rng.standard_normal((T, 2))
    rel = RelFilterParams()

    x_old, P_old = (np.asarray(a) for a in _old_runner(name)(rel, RelInputs(d, delta, u)))
    x_new, P_new, info, _ = run(name, _params(rel=rel, sigma_range=0.0, period=PERIOD),
                                EventInputs(d, delta, u, np.full(T, PERIOD), np.zeros((T, 2))))
    assert info.updated[1:].all() and not info.updated[0]
    for new, old in ((x_new, x_old), (P_new, P_old)):
        scale = np.max(np.abs(old))
        assert np.max(np.abs(new - old)) <= 1e-10 * scale
    # and the comparison is not vacuous: the filter moved far from its start x = 0
    assert np.linalg.norm(x_new[-1, :2]) > 1.0


# --------------------------------------------------------------------------- 2. irregular ranges


@pytest.mark.parametrize("irregular_dt", [False, True], ids=["dt_fixed", "dt_irregular"])
def test_sparse_ranges_converge(irregular_dt):
    """Ranges at random steps (1 in 5 to 1 in 30), noise-free VIO and ranges, started 0.36 m
    from the truth. Filters on exact geometry (bias-compensated KF, RLS, range EKF) reach the
    truth: error < 0.05 m at the end and over the last 100 steps (measured <= 1e-3 m: the
    bias-compensated KF's tr(Sigma_delta n)/2 and the small R keep it above 0). The classical
    and modified KFs keep the paper's one-VIO-step lag: their error over the last 100 steps
    stays below the largest single VIO displacement max ||delta_k|| (measured <= 0.75 of it;
    0.047 m with dt = 0.1, 0.095 m with dt up to 0.2), yet is clearly larger than the
    bias-compensated KF's (> 5x; measured >= 20x), so the tolerance does see the lag."""
    params = _params(rel=CLEAN_REL, sigma_range=1e-4)
    for seed in range(4):
        _, p, delta, u, dt, idx = pair(seed, irregular_dt)
        inputs = EventInputs(ranges(p, idx), delta, u, dt, np.zeros((T, 2)))
        start = start_near(p)
        err = {}
        for name in rf.EVENT_METHODS:
            x, P, info, _ = run(name, params, inputs, start)
            assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
            assert info.updated.sum() >= len(idx) - 1  # every range used (the chains skip the first)
            err[name] = pos_err(x, p)
        max_step = np.max(np.linalg.norm(delta, axis=1))
        for name in EXACT_NAMES:
            assert err[name][-1] < 0.05, (seed, name, err[name][-1])
            assert err[name][-100:].max() < 0.05, (seed, name)
        for name in LAG_NAMES:
            assert err[name][-100:].max() < max_step, (seed, name, err[name][-100:].max(), max_step)
            assert err[name][-100:].mean() > 5 * err["bias_compensated_kf"][-100:].mean(), (seed, name)


# --------------------------------------------------------------------------- 3. lever arms


def test_lever_arms_in_the_model():
    """Ranges ||p + l_k|| with a 0.2 m lever arm rotating at 0.7 rad/s (a yawing drone),
    noise-free otherwise. With the lever passed, the exact-geometry filters converge
    (mean error over the last 100 steps < 0.01 m; measured <= 4.2e-4 m) and the lagging KFs stay
    within their one-step lag (< 0.06 m; measured <= 0.043 m); with lever = 0 passed, every
    filter is clearly worse: > 0.05 m (measured >= 0.096 m) and > 2x the with-lever error
    (measured >= 2.9x for the KFs, >= 290x for the others)."""
    params = _params(rel=CLEAN_REL, sigma_range=1e-4)
    for seed in range(5):
        rng, p, delta, u, dt, idx = pair(seed)
        yaw = 0.7 * np.cumsum(dt) + rng.uniform(0, 2 * np.pi)
        lever = 0.2 * np.stack([np.cos(yaw), np.sin(yaw)], 1)
        d = ranges(p, idx, lever)
        start = start_near(p)
        for name in rf.EVENT_METHODS:
            e_with = pos_err(run(name, params, EventInputs(d, delta, u, dt, lever), start)[0], p)[-100:].mean()
            e_without = pos_err(run(name, params, EventInputs(d, delta, u, dt, 0 * lever), start)[0], p)[-100:].mean()
            assert e_with < (0.06 if name in LAG_NAMES else 0.01), (seed, name, e_with)
            assert e_without > 0.05 and e_without > 2 * e_with, (seed, name, e_with, e_without)


# --------------------------------------------------------------------------- 4. robust update


def test_gate_and_huber_against_outliers():
    """Ranges with 0.02 m noise and three +2 m outliers (the middle event, 4 events later,
    the third-last). Error = mean position error from the first outlier to the end (the
    final step alone can catch an unprotected filter at a moment of recovery).

    * gate = 3: every outlier step reports STATUS_GATED with updated False; the gate costs
      at most the range right after each outlier (the chain filters difference consecutive
      ranges, so that one's innovation is the outlier's too) for the exact-geometry
      filters; error < 0.25x the unprotected one (measured <= 0.13x).
    * huber = 1.5: no range rejected, error < 0.5x the unprotected one (measured <= 0.13x).
    Six seeds."""
    names = rf.EVENT_METHODS
    for seed in range(6):
        rng, p, delta, u, dt, idx = pair(seed)
        d = ranges(p, idx, noise=0.02, rng=rng)
        K = len(idx)
        out = idx[[K // 2, K // 2 + 4, K - 3]]
        d[out] += 2.0
        inputs = EventInputs(d, delta, u, dt, np.zeros((T, 2)))
        start = start_near(p)
        for name in names:
            e = {}
            for how, kw in (("none", {}), ("gate", dict(gate=3.0)), ("huber", dict(huber=1.5))):
                x, _, info, _ = run(name, _params(rel=CLEAN_REL, sigma_range=4e-4, **kw), inputs, start)
                e[how] = pos_err(x, p)[out[0]:].mean()
                gated = np.nonzero(info.status == STATUS_GATED)[0]
                if how == "gate":
                    assert np.all(info.status[out] == STATUS_GATED), (seed, name)
                    assert not info.updated[out].any()
                    assert not info.updated[gated].any()
                    if name in EXACT_NAMES:
                        after = idx[np.searchsorted(idx, out) + 1]
                        allowed = set(out) | (set(after) if name in CHAIN_NAMES else set())
                        assert set(gated) <= allowed, (seed, name, gated, out)
                else:
                    assert len(gated) == 0
            assert e["gate"] < 0.25 * e["none"], (seed, name, e)
            assert e["huber"] < 0.5 * e["none"], (seed, name, e)


# --------------------------------------------------------------------------- 5. log-likelihood


def test_loglik_per_step():
    """info.loglik is the log density of the innovation over the rows that ran:
    0 where none ran, finite elsewhere; for the KFs it equals scipy's multivariate normal
    log density of innovation[rows] with S[rows, rows] (rows: the y row when updated, the
    two xi rows once the chain exists); for the range EKF and RLS the scalar
    -0.5 (nu^2 / S + log S + log 2 pi) from innovation[0] and S[0, 0]. Includes gated
    steps (xi rows only). Tolerance 1e-9 absolute (a few units of log density, summed
    in a different order)."""
    rng, p, delta, u, dt, idx = pair(3)
    d = ranges(p, idx, noise=0.02, rng=rng)
    d[idx[len(idx) // 2]] += 2.0
    inputs = EventInputs(d, delta, u, dt, np.zeros((T, 2)))
    params = _params(rel=CLEAN_REL, sigma_range=4e-4, gate=3.0)
    for name in rf.EVENT_METHODS:
        _, _, info, _ = run(name, params, inputs, start_near(p))
        ll = info.loglik
        assert np.all(np.isfinite(ll))
        if name in KF_NAMES:
            ran = np.arange(T) > idx[0]  # xi rows from the step after the first range on
        else:
            ran = info.updated
        assert np.all(ll[~ran] == 0.0)
        assert np.all(ll[ran] != 0.0)
        assert ran.sum() > 20
        if name in KF_NAMES:
            assert (info.status == STATUS_GATED).sum() >= 1
            for k in np.nonzero(ran)[0]:
                rows = [0, 1, 2] if info.updated[k] else [1, 2]
                ref = stats.multivariate_normal(np.zeros(len(rows)), info.S[k][np.ix_(rows, rows)]).logpdf(
                    info.innovation[k, rows])
                assert abs(ll[k] - ref) < 1e-9, (name, k, ll[k], ref)
        else:
            nu, S = info.innovation[ran, 0], info.S[ran, 0, 0]
            ref = -0.5 * (nu * nu / S + np.log(S) + np.log(2 * np.pi))
            np.testing.assert_allclose(ll[ran], ref, rtol=0, atol=1e-9)
            assert np.all(info.innovation[~ran] == 0.0)


# --------------------------------------------------------------------------- 6. non-finite inputs


def test_nan_delta_breaks_the_chain_nan_range_does_not():
    """A NaN delta on a step without range: the next range finds no chain (updated False,
    status NO_PREVIOUS_RANGE) for the chain filters, the one after updates again; the range
    EKF (no chain) updates at once. A NaN delta on a range step: status NONFINITE_INPUT.
    A missing range inside a chain (NaN) leaves the chain intact (next range OK), and +inf
    is the same as NaN, bit for bit. No NaN ever reaches x or P."""
    rng, p, delta, u, dt, idx = pair(1)
    d = ranges(p, idx, noise=0.02, rng=rng)
    j = (idx[10] + idx[11]) // 2  # a step without range, inside a chain
    delta_bad = delta.copy()
    delta_bad[j] = [np.nan, 0.0]
    delta_bad[idx[18]] = [0.0, np.nan]  # on a range step
    d_gap = d.copy()
    d_gap[idx[25]] = np.nan  # a lost range
    d_inf = d_gap.copy()
    d_inf[np.isnan(d_inf)] = np.inf
    lever = np.zeros((T, 2))
    params = _params(rel=CLEAN_REL, sigma_range=4e-4)
    start = start_near(p)
    for name in rf.EVENT_METHODS:
        x, P, info, _ = run(name, params, EventInputs(d_gap, delta_bad, u, dt, lever), start)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P)), name
        if name in CHAIN_NAMES:
            assert not info.updated[idx[11]] and info.status[idx[11]] == STATUS_NO_PREVIOUS_RANGE, name
        else:
            assert info.updated[idx[11]] and info.status[idx[11]] == STATUS_OK
        assert info.updated[idx[12]] and info.status[idx[12]] == STATUS_OK, name
        assert not info.updated[idx[18]] and info.status[idx[18]] == STATUS_NONFINITE_INPUT, name
        assert not info.updated[idx[25]] and info.status[idx[25]] == STATUS_NO_PREVIOUS_RANGE
        assert info.updated[idx[26]] and info.status[idx[26]] == STATUS_OK, name  # the chain went on
        x_inf, P_inf, info_inf, _ = run(name, params, EventInputs(d_inf, delta_bad, u, dt, lever), start)
        np.testing.assert_array_equal(x_inf, x)
        np.testing.assert_array_equal(P_inf, P)
        np.testing.assert_array_equal(info_inf.status, info.status)
        assert pos_err(x, p)[-1] < 0.1, name  # and the filter still tracks (measured <= 0.057 m)


def test_nan_lever_on_a_range_step_does_not_poison_the_state():
    """The module docstring's promise (a non-finite input skips the rows, the state is never
    poisoned) for the lever arm, which enters ``finite_delta``."""
    rng, p, delta, u, dt, idx = pair(0)
    lever = np.zeros((T, 2))
    lever[idx[5]] = np.nan
    params = _params(rel=CLEAN_REL, sigma_range=1e-4)
    for name in rf.EVENT_METHODS:
        x, P, info, _ = run(name, params, EventInputs(ranges(p, idx), delta, u, dt, lever), start_near(p))
        assert info.status[idx[5]] == STATUS_NONFINITE_INPUT
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P)), name


# --------------------------------------------------------------------------- 7. initialisation

K_MAX = 64  # range events, padded (one compile of the grid posterior)


@functools.lru_cache(maxsize=None)
def _grid(params: InitParams):
    return jax.jit(lambda d, s, lever, n, valid: grid_posterior(d, s, lever, n, valid, params))


def events(p, delta, dt, idx, noise, rng):
    """A pair's range events padded to K_MAX: (d, s, lever, n, valid) and theta = p at the first."""
    K = len(idx)
    cum = np.cumsum(delta, 0)
    tcum = np.cumsum(dt)
    d = np.ones(K_MAX)
    s = np.zeros((K_MAX, 2))
    n = np.zeros(K_MAX)
    valid = np.zeros(K_MAX, bool)
    d[:K] = np.linalg.norm(p[idx], axis=1) + noise * rng.standard_normal(K)
    s[:K] = cum[idx] - cum[idx[0]]
    n[:K] = (tcum[idx] - tcum[idx[0]]) / PERIOD
    valid[:K] = True
    return (d, s, np.zeros((K_MAX, 2)), n, valid), p[idx[0]]


def test_grid_posterior_starts_once_on_2d_motion():
    """Orbit (2-D relative motion), ranges with 0.02 m noise: the start criterion holds at
    exactly one event, not before min_ranges ranges, and the posterior mean there is within
    0.3 m of theta (measured <= 0.031 m). With min_ranges = 8 (the posterior is already tight
    by then) the start is exactly the 8th event."""
    for seed in range(4):
        rng, p, delta, u, dt, idx = pair(seed)
        ev, theta = events(p, delta, dt, idx, 0.02, rng)
        for min_ranges in (3, 8):
            post = jax.tree_util.tree_map(np.asarray, _grid(InitParams(min_ranges=float(min_ranges)))(*ev))
            ks = np.nonzero(post.start)[0]
            assert len(ks) == 1, (seed, ks)
            k = ks[0]
            assert k >= min_ranges - 1 and not post.ready[:k].any()
            assert post.major_std[k] < 0.3
            assert np.linalg.norm(post.mean[k] - theta) < 0.3, (seed, post.mean[k], theta)
            if min_ranges == 8:
                assert k == 7
            assert not post.ready[len(idx):].any()  # padding never starts


def test_grid_posterior_never_starts_on_a_straight_line():
    """Straight-line relative motion (0.3 m/s along x, 1.5 m off the line): theta and its
    mirror image across the line explain the ranges equally, the posterior stays bimodal
    and its major standard deviation stays ~1.5 m (asserted > 1.0 m; measured >= 1.31 m), far above start_std:
    no start."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        dt = np.full(T, PERIOD)
        delta = np.tile([0.03, 0.0], (T, 1))
        p = np.array([-2.0, 1.5]) + np.cumsum(delta, 0)
        idx = range_steps(rng)
        ev, _ = events(p, delta, dt, idx, 0.02, rng)
        post = jax.tree_util.tree_map(np.asarray, _grid(InitParams())(*ev))
        assert not post.start.any() and not post.ready.any()
        assert post.major_std[:len(idx)].min() > 1.0


def test_run_started_hands_over_the_posterior():
    """start_inputs + run_started: at the start event's step each filter's position is
    exactly the posterior mean + the displacement since the first range, its P_pp the
    posterior covariance (1e-12: RLS stores theta = p - s and adds s back), ``started``
    flips there; before, the filter ran on its own (x_0 = 0). Afterwards the exact-geometry
    filters track the truth (final error < 0.1 m; measured <= 0.054 m)."""
    rng, p, delta, u, dt, idx = pair(2)
    ev, _ = events(p, delta, dt, idx, 0.02, rng)
    post = _grid(InitParams())(*ev)
    ev_step = np.zeros(K_MAX, int)
    ev_step[:len(idx)] = idx
    st, p0, P0 = (np.asarray(a) for a in start_inputs(post, jnp.asarray(ev_step), jnp.asarray(ev[1]), T))
    post = jax.tree_util.tree_map(np.asarray, post)
    k_ev = int(np.nonzero(post.start)[0][0])
    k = idx[k_ev]
    assert np.nonzero(st)[0].tolist() == [k]
    np.testing.assert_allclose(p0[k], post.mean[k_ev] + ev[1][k_ev], rtol=0, atol=1e-15)
    params = _params(rel=CLEAN_REL, sigma_range=4e-4)
    d = ev[0][:len(idx)]
    dd = np.full(T, np.nan)
    dd[idx] = d
    inputs = EventInputs(dd, delta, u, dt, np.zeros((T, 2)))
    for name in rf.EVENT_METHODS:
        x, P, _, started = run(name, params, inputs, (st, p0, P0))
        np.testing.assert_allclose(x[k, :2], post.mean[k_ev] + ev[1][k_ev], rtol=0, atol=1e-12)
        np.testing.assert_allclose(P[k, :2, :2], post.cov[k_ev], rtol=0, atol=1e-12)
        assert not started[:k].any() and started[k:].all()
        if name in EXACT_NAMES:
            assert pos_err(x, p)[-1] < 0.1, (name, pos_err(x, p)[-1])


# --------------------------------------------------------------------------- 8. registry


@pytest.mark.parametrize("name", rf.EVENT_METHODS)
def test_registry_filters_jit_and_vmap(name):
    """make_event_filter(name): init and step under jax.jit(jax.vmap(...)) over 3 pairs give
    each pair's unbatched run (1e-12 relative: the same arithmetic, batched)."""
    filt = rf.make_event_filter(name)
    assert filt.name == name
    params = _params(rel=CLEAN_REL, sigma_range=4e-4)
    seqs = []
    for seed in range(3):
        rng, p, delta, u, dt, idx = pair(seed)
        seqs.append(EventInputs(ranges(p, idx, noise=0.02, rng=rng), delta, u, dt, np.zeros((T, 2))))
    batch = jax.tree_util.tree_map(lambda *a: np.stack(a, 1), *seqs)  # time-major (T, 3, ...)
    init = jax.jit(jax.vmap(lambda _: filt.init(params)))
    step = jax.vmap(filt.step, in_axes=(0, 0, None))

    @jax.jit
    def go(state, inputs):
        return jax.lax.scan(lambda s, i: (lambda s2, info: (s2, (s2.x, info.updated)))(*step(s, i, params)),
                            state, inputs)

    state0 = init(jnp.arange(3))
    assert state0.x.shape == (3, 4) and state0.P.shape == (3, 4, 4)
    _, (xb, upd) = go(state0, batch)
    xb, upd = np.asarray(xb), np.asarray(upd)
    assert xb.shape == (T, 3, 4)
    for b in range(3):
        x, _, info, _ = run(name, params, seqs[b])
        np.testing.assert_allclose(xb[:, b], x, rtol=1e-12, atol=1e-12 * np.max(np.abs(x)))
        np.testing.assert_array_equal(upd[:, b], info.updated)
    assert not np.allclose(xb[:, 0], xb[:, 1])  # three different pairs


def test_registry_unknown_name():
    with pytest.raises(ValueError) as exc:
        rf.make_event_filter("ukf")
    msg = str(exc.value)
    assert "ukf" in msg
    for name in rf.EVENT_METHODS:
        assert name in msg


# --------------------------------------------------------------------------- minimum baseline, tempering


def test_min_baseline_skips_close_ranges():
    """A range every 0.1 s with min_baseline 0.45 s: the chain filters use every fifth range
    (the first at least 0.45 s after the last one taken; 4 x 0.1 s is 0.4 s, 5 x 0.1 s is
    0.5 s), flag the others STATUS_SHORT_BASELINE, and still converge (final error < 0.05 m);
    the range EKF ignores the baseline and takes them all."""
    from circumnav_jax.estimation.vio_clock_kf import STATUS_SHORT_BASELINE

    rng, p, delta, u, dt, _ = pair(0, irregular_dt=False)
    idx = np.arange(T)
    params = _params(rel=CLEAN_REL, sigma_range=1e-4, min_baseline=0.45)
    inputs = EventInputs(ranges(p, idx), delta, u, dt, np.zeros((T, 2)))
    for name in CHAIN_NAMES + ("range_ekf",):
        x, P, info, _ = run(name, params, inputs, start_near(p))
        if name == "range_ekf":
            assert info.updated[1:].all(), name
            continue
        upd = np.nonzero(info.updated)[0]
        assert np.all(np.diff(upd) == 5), (name, upd[:10])
        assert np.all(info.status[1:][~info.updated[1:]] == STATUS_SHORT_BASELINE), name
        assert pos_err(x, p)[-1] < 0.05, name


def test_grid_posterior_tempers_bursts_of_ranges():
    """Ranges one period apart count as one per ``decorrelation`` periods: the tempered
    posterior after a dense burst is broader than the untempered one (which treats the
    correlated errors as independent), by about sqrt(10) on the major axis (asserted > 2x)."""
    rng, p, delta, u, dt, _ = pair(1, irregular_dt=False)
    idx = np.arange(0, K_MAX)  # 6.4 s of ranges every 0.1 s
    ev, _ = events(p, delta, dt, idx, 0.05, rng)
    tempered = jax.tree_util.tree_map(np.asarray, _grid(InitParams(decorrelation=10.0))(*ev))
    naive = jax.tree_util.tree_map(np.asarray, _grid(InitParams(decorrelation=1e-9))(*ev))
    k = len(idx) - 1
    assert tempered.major_std[k] > 2.0 * naive.major_std[k], (tempered.major_std[k], naive.major_std[k])


@pytest.mark.parametrize("name", CHAIN_NAMES)
def test_fixed_rate_filters_carry_the_loglik(name):
    """The fixed-rate filters' Info.loglik is log N(innovation; 0, S) where the update ran
    (scipy's density, 1e-9), 0 on the first step (no previous range)."""
    rng, p, delta, u, dt, _ = pair(2, irregular_dt=False)
    f = rf.make_filter(name, PERIOD)
    prm = RelFilterParams()
    step = jax.jit(f.step)
    state = f.init(prm)
    d = np.linalg.norm(p, axis=1) + 0.05 * rng.standard_normal(T)
    for k in range(20):
        state, info = step(state, RelInputs(jnp.asarray(d[k]), jnp.asarray(delta[k]), jnp.asarray(u[k])), prm)
        if k == 0:
            assert float(info.loglik) == 0.0 and not bool(info.updated)
            continue
        inn, S = np.asarray(info.innovation), np.asarray(info.S)
        ref = stats.multivariate_normal(np.zeros(inn.shape[0]), S).logpdf(inn)
        assert float(info.loglik) == pytest.approx(ref, abs=1e-9), (name, k)

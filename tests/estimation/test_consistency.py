"""Statistical consistency (NEES / NIS) of the classical relative KF where its model is exact.

Data come from the filter's own linear-Gaussian model, fed through the real
``classical_kf`` step (ranges and all):

  x_k = A x_{k-1} + B u_{k-1} + w_k,  w_k ~ N(0, Q),  Q = diag(q)      (eq:relative_dynamic_uav)
  x_0 ~ N(0, p0 I)  (so xhat_0 = 0, P_0 = p0 I is the correct prior)
  delta_k = dt v_k + n_k - dt^2 u_{k-1},  n_k ~ N(0, diag(Sigma*_1, Sigma*_2))
  y_k = delta_k' p_k + m_k,  m_k ~ N(0, Sigma*_0)

so xi_k = delta_k + dt^2 u_{k-1} = dt v_k + n_k and z_k = H_k x_k + noise with the TRUE H_k
= [[delta_k', 0], [0, dt I]] (the regressor delta_k is known: no errors in variables).
Ranges are constructed so that the filter's y = (d_k^2 - d_{k-1}^2 - ||delta_k||^2)/2 equals
y_k: d_1 = 100 m, d_k^2 = d_{k-1}^2 + 2 y_k + ||delta_k||^2. Although H_k depends on n_k,
the likelihood of (delta_k, y_k) as a function of x_k is exactly the KF's Gaussian one, so
the KF is the exact posterior: each NEES_k ~ chi2(4), and the NIS sequence is i.i.d.
chi2(3) (innovations of the exact filter are independent).

Statistics (M = 400 independent trials, T = 300 steps, each at two-sided 95 %):
* ANIS over all M (T - 1) updates: M (T-1) ANIS ~ chi2(3 M (T-1)) exactly (i.i.d. NIS), so
  the bounds are chi2.ppf(0.025 / 0.975, 3 M (T-1)) / (M (T-1)) (about +-0.6 %).
* ANEES at J = 10 checkpoints (every 30 steps): M ANEES_k ~ chi2(4 M) exactly at each k,
  but the checkpoints of one trial are correlated, so each uses Bonferroni-corrected
  bounds chi2.ppf(0.025 / J, 4M)/M ... (family level 5 %, valid under any correlation;
  about +-10 %).
* Time-averaged NEES: NEES is strongly correlated in time (correlation time ~ 100 steps
  here), so chi2(M T n) bounds would be far too tight. Instead each trial's time average
  has mean exactly n = 4, trials are i.i.d., and the grand mean's 95 % t interval over
  trials (``metrics.pooled_anees``: the across-trial SD / sqrt(M) times t_{M-1}; about
  +-2 %) must contain 4 (verdict "consistent").
* Per-instant coverage: the share of all T instants whose ANEES lies inside the
  per-instant bounds chi2(4M)/M (not Bonferroni-corrected) is 0.95 within its binomial
  tolerance on the effective number of instants (``metrics.instant_coverage``).

Power: the negative checks show that a filter whose covariance is wrong by 20 % (P and S
scaled by 1.2 or 0.8), or a filter run with R scaled by 2, leaves these bounds, is called
"optimistic" or "pessimistic" by the pooled interval on the side the scaling predicts, and
fails the coverage.
"""

import functools

import jax
import numpy as np
import pytest
from scipy import stats

from circumnav_jax.estimation import filter_registry as rf
from circumnav_jax.experiment import metrics
from circumnav_jax.sim import scenario
from circumnav_jax.estimation.relative_kf import RelInputs

DT = 0.1
M, T, J = 400, 300, 10
LEVEL = 0.05
CHECKPOINTS = np.arange(1, J + 1) * (T // J) - 1


def simulate_linear_gaussian(rng, q, sig, p0, n_trials=M, n_steps=T):
    """Truth x (B, T, 4) and the RelInputs that make classical_kf see z = H x + v."""
    A = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    Bm = np.vstack([np.zeros((2, 2)), DT * np.eye(2)])
    x = np.sqrt(p0) * rng.standard_normal((n_trials, 4))
    ph = rng.uniform(0, 2 * np.pi, (n_trials, 1))
    xs, ds, deltas, us = [], [], [], []
    D = np.full(n_trials, 100.0 ** 2)
    for k in range(1, n_steps + 1):
        u = 0.5 * np.concatenate([np.sin(0.05 * k + ph), np.cos(0.03 * k + 2 * ph)], -1)  # u_{k-1}
        x = x @ A.T + u @ Bm.T + np.sqrt(q) * rng.standard_normal((n_trials, 4))
        n = np.sqrt(sig[1:]) * rng.standard_normal((n_trials, 2))
        delta = DT * x[:, 2:] + n - DT * DT * u
        y = np.sum(delta * x[:, :2], -1) + np.sqrt(sig[0]) * rng.standard_normal(n_trials)
        if k > 1:
            D = D + 2.0 * y + np.sum(delta * delta, -1)
        xs.append(x)
        ds.append(np.sqrt(D))
        deltas.append(delta)
        us.append(u)
    inputs = RelInputs(np.stack(ds, 1), np.stack(deltas, 1), np.stack(us, 1))
    return np.stack(xs, 1), inputs


@functools.lru_cache(maxsize=None)
def _runner():
    filt = rf.make_filter("kf", DT)

    def run(p, inp):
        _, (s, info) = rf.run_filter(filt, p, inp)
        return s.x, s.P, info.nis, info.updated

    return jax.jit(jax.vmap(run, in_axes=(None, 0)))


def run_kf(params, inputs):
    return [np.asarray(v) for v in _runner()(params, inputs)]


def statistics(x_true, x_hat, P, nis, updated, p_scale=1.0, s_scale=1.0):
    """(ANIS, ANEES at the checkpoints, the NEES (M, T))."""
    e = x_true - x_hat
    nees = np.einsum("...i,...i->...", e, np.linalg.solve(p_scale * P, e[..., None])[..., 0])
    anis = nis[updated].mean() / s_scale
    return anis, nees[:, CHECKPOINTS].mean(0), nees


def bounds(n_updates, n=4, m=3):
    nu = m * n_updates
    anis_b = stats.chi2.ppf([LEVEL / 2, 1 - LEVEL / 2], nu) / n_updates
    a = LEVEL / J
    anees_b = stats.chi2.ppf([a / 2, 1 - a / 2], n * M) / M
    return anis_b, anees_b


@pytest.fixture(scope="module")
def experiment():
    prm = scenario.default_params().filt
    q, sig, p0 = np.asarray(prm.q), np.asarray(prm.sigma_star), float(prm.p0)
    x_true, inputs = simulate_linear_gaussian(np.random.default_rng(2024), q, sig, p0)
    params = prm._replace(sigma_delta=np.zeros(2))
    return x_true, inputs, params


def _check(x_true, out, **scale):
    x_hat, P, nis, upd = out
    anis, anees_k, nees = statistics(x_true, x_hat, P, nis, upd, **scale)
    anis_b, anees_b = bounds(int(upd.sum()))
    pooled = metrics.pooled_anees(nees.sum(1), nees.shape[1], 4, level=1 - LEVEL)
    return dict(
        anis=anis, anis_ok=anis_b[0] <= anis <= anis_b[1], anis_b=anis_b,
        anees_k=anees_k, anees_in=(anees_b[0] <= anees_k) & (anees_k <= anees_b[1]), anees_b=anees_b,
        pooled=pooled, coverage=metrics.instant_coverage(nees, 4, level=1 - LEVEL),
    )


def test_nees_nis_inside_chi2_bounds(experiment):
    x_true, inputs, params = experiment
    out = run_kf(params, inputs)
    assert out[3][:, 0].sum() == 0 and out[3][:, 1:].all()  # every step but the first updates
    r = _check(x_true, out)
    assert r["anis_ok"], (r["anis"], r["anis_b"])
    assert r["anees_in"].all(), (r["anees_k"], r["anees_b"])
    assert r["pooled"]["verdict"] == "consistent", r["pooled"]
    assert r["coverage"]["ok"], r["coverage"]


@pytest.mark.parametrize("scale", [1.2, 0.8])
def test_covariance_wrong_by_20_percent_is_detected(scale, experiment):
    """Negative check: the same estimates with P and S reported 20 % too large / small."""
    x_true, inputs, params = experiment
    out = run_kf(params, inputs)
    r = _check(x_true, out, p_scale=scale, s_scale=scale)
    assert not r["anis_ok"], r["anis"]
    # P reported too large -> NEES too small: pessimistic; too small -> optimistic
    assert r["pooled"]["verdict"] == ("pessimistic" if scale > 1 else "optimistic"), r["pooled"]
    assert not r["coverage"]["ok"], r["coverage"]
    assert (~r["anees_in"]).sum() >= J // 2, r["anees_k"]


def test_filter_with_doubled_R_is_detected(experiment):
    """Negative check: the filter run with Sigma* scaled by 2 (a mis-tuned R)."""
    x_true, inputs, params = experiment
    out = run_kf(params._replace(sigma_star=2.0 * np.asarray(params.sigma_star)), inputs)
    r = _check(x_true, out)
    assert not r["anis_ok"], r["anis"]
    assert r["pooled"]["verdict"] != "consistent", r["pooled"]
    assert not r["coverage"]["ok"], r["coverage"]
    assert (~r["anees_in"]).sum() >= J // 2, r["anees_k"]

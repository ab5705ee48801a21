"""Property tests of Algorithm 1 (UWB preprocessing: 3-sigma gate, EWM, reset, downsample).

The JAX functions are compiled once per shape; the samples, sigma*, beta and reset_after
are traced arguments (``n_rej >= reset_after`` works with a traced int), so hypothesis
examples reuse the compiled code.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from circumnav_jax.reference import numpy_filters as nr
from circumnav_jax.estimation import uwb_preprocessing as uwb
from circumnav_jax.estimation.uwb_preprocessing import UwbParams

R_PER_PERIOD = 20
N_PERIODS = 3
L = R_PER_PERIOD * N_PERIODS
RESET_AFTER = (1, 3, 20)
SETTINGS = settings(max_examples=40, deadline=None)


@functools.lru_cache(maxsize=None)
def _jax_samples():
    """Per-sample outputs over a flat raw sequence: d, n_rejected, UwbInfo (each (L,))."""

    def run(raw, sigma, beta, reset_after):
        p = UwbParams(sigma, beta)

        def body(s, r):
            s, info = uwb.sample_step(s, r, p, reset_after)
            return s, (s.d, s.n_rejected, info)

        return jax.lax.scan(body, uwb.init(jnp.float64), raw)[1]

    return jax.jit(run)


@functools.lru_cache(maxsize=None)
def _jax_periods():
    """filter_period scanned over periods: raw (P, R) -> (d_k (P,), UwbInfo with (P,) fields)."""

    def run(raw, sigma, beta, reset_after):
        p = UwbParams(sigma, beta)

        def body(s, r):
            s, d_k, info = uwb.filter_period(s, r, p, reset_after)
            return s, (d_k, s.n_rejected, info)

        return jax.lax.scan(body, uwb.init(jnp.float64), raw)[1]

    return jax.jit(run)


def jax_samples(reset_after):
    return lambda raw, sigma, beta: _jax_samples()(raw, sigma, beta, np.int32(reset_after))


def jax_periods(reset_after):
    return lambda raw, sigma, beta: _jax_periods()(raw, sigma, beta, np.int32(reset_after))


def np_samples(raw, sigma, beta, reset_after):
    d, n = np.full(1, np.nan), np.zeros(1, np.int32)
    out = []
    for r in raw:
        d, n, acc, rej, res, mis = nr.uwb_sample_step_numpy(d, n, np.array([r]), sigma, beta, reset_after)
        out.append((d[0], n[0], acc[0], rej[0], res[0], mis[0]))
    return [np.array(c) for c in zip(*out)]


# no subnormals: XLA on CPU flushes them to zero, NumPy does not (irrelevant for ranges)
raw_value = st.one_of(
    st.floats(0.0, 20.0, allow_subnormal=False),
    st.floats(4.5, 5.5),  # dense around one level, so that the gate both accepts and rejects
    st.sampled_from([np.nan, np.inf, -np.inf]),
)
raw_seq = st.lists(raw_value, min_size=L, max_size=L).map(np.array)
sigma_st = st.floats(1e-3, 1.0)
beta_st = st.floats(0.0, 0.99)
reset_st = st.sampled_from(RESET_AFTER)


@SETTINGS
@given(raw=raw_seq, sigma=sigma_st, beta=beta_st, reset_after=reset_st)
def test_jax_equals_numpy(raw, sigma, beta, reset_after):
    """Per sample and per period, JAX and the NumPy Algorithm 1 agree: identical NaN
    positions, rejection counts and accepted / rejected / reset / missing flags, values to
    rtol 1e-13 (XLA may contract beta d + (1 - beta) raw into an FMA, an ulp apart)."""
    d, n, info = jax_samples(reset_after)(raw, sigma, beta)
    d_np, n_np, acc, rej, res, mis = np_samples(raw, sigma, beta, reset_after)
    # atol: XLA on CPU flushes subnormal results (< 2.2e-308) to zero, NumPy keeps them
    np.testing.assert_allclose(np.asarray(d), d_np, rtol=1e-13, atol=1e-300)
    np.testing.assert_array_equal(np.asarray(n), n_np)
    np.testing.assert_array_equal(np.asarray(info.accepted).astype(bool), acc)
    np.testing.assert_array_equal(np.asarray(info.rejected).astype(bool), rej)
    np.testing.assert_array_equal(np.asarray(info.resets).astype(bool), res)
    np.testing.assert_array_equal(np.asarray(info.missing).astype(bool), mis)

    dk, nk, pinfo = jax_periods(reset_after)(raw.reshape(N_PERIODS, R_PER_PERIOD), sigma, beta)
    dn, nn = np.full(1, np.nan), np.zeros(1, np.int32)
    for p in range(N_PERIODS):
        dn, nn, dkn, cnt = nr.uwb_filter_period_numpy(dn, nn, raw.reshape(N_PERIODS, -1)[p][None],
                                                      sigma, beta, reset_after)
        np.testing.assert_allclose(np.asarray(dk[p]), dkn[0], rtol=1e-13, atol=0)
        np.testing.assert_array_equal(np.asarray(nk[p]), nn[0])
        for f in ("accepted", "rejected", "resets", "missing"):
            assert int(getattr(pinfo, f)[p]) == int(cnt[f][0]), f
    # the whole-run helper agrees with the per-period loop
    np.testing.assert_allclose(
        nr.uwb_preprocess_numpy(raw.reshape(1, N_PERIODS, R_PER_PERIOD), sigma, beta, reset_after)[0],
        np.asarray(dk), rtol=1e-13, atol=0)


@SETTINGS
@given(raw=raw_seq, sigma=sigma_st, beta=beta_st, reset_after=reset_st)
def test_output_is_convex_combination_and_never_nan(raw, sigma, beta, reset_after):
    """The kept value is NaN only before the first finite sample; afterwards it is finite
    and lies in [min, max] of the raw samples accepted since the last reset (the reset
    raw value included): the EWM is a convex combination. Rejected or missing samples
    leave it unchanged. Tolerance: 1e-12 * max(1, |value|) for EWM rounding."""
    d, _, info = jax_samples(reset_after)(raw, sigma, beta)
    d = np.asarray(d)
    acc, res = np.asarray(info.accepted).astype(bool), np.asarray(info.resets).astype(bool)
    finite = np.isfinite(raw)
    first = np.argmax(finite) if finite.any() else L
    assert np.all(np.isnan(d[:first]))
    assert np.all(np.isfinite(d[first:]))
    seg = []
    prev = np.nan
    for n in range(L):
        if res[n]:
            seg = [raw[n]]
            assert d[n] == raw[n]
        elif acc[n]:
            seg.append(raw[n])
        else:
            np.testing.assert_array_equal(d[n], prev)  # held (NaN before the first sample)
        if seg:
            lo, hi = min(seg), max(seg)
            tol = 1e-12 * max(1.0, abs(hi))
            assert lo - tol <= d[n] <= hi + tol, (n, d[n], lo, hi)
        prev = d[n]


@SETTINGS
@given(c=st.floats(0.05, 100.0), sigma=sigma_st, beta=beta_st, reset_after=reset_st)
def test_constant_input_returns_constant(c, sigma, beta, reset_after):
    """A constant raw sequence gives that constant at every period (rtol 1e-12: the EWM
    beta c + (1 - beta) c may differ from c by an ulp per sample)."""
    dk, nk, info = jax_periods(reset_after)(np.full((N_PERIODS, R_PER_PERIOD), c), sigma, beta)
    np.testing.assert_allclose(np.asarray(dk), c, rtol=1e-12)
    assert np.all(np.asarray(info.rejected) == 0) and np.all(np.asarray(info.resets) == 0)
    assert np.all(np.asarray(info.accepted) == R_PER_PERIOD)


@SETTINGS
@given(
    c=st.floats(0.5, 50.0),
    sigma=st.floats(1e-3, 0.5),
    jump_in_sigmas=st.floats(3.05, 30.0),
    sign=st.sampled_from([-1.0, 1.0]),
    beta=beta_st,
    reset_after=reset_st,
    n1=st.integers(1, 30),
)
def test_step_change_rejected_until_reset(c, sigma, jump_in_sigmas, sign, beta, reset_after, n1):
    """c for n1 samples, then c + j with |j| > 3 sigma*: the first reset_after - 1 samples
    of the new level are rejected (value held at c, n_rejected = 1, 2, ...), the
    reset_after-th resets to c + j exactly, and the value then follows c + j."""
    j = sign * jump_in_sigmas * sigma
    raw = np.concatenate([np.full(n1, c), np.full(L - n1, c + j)])
    d, n, info = jax_samples(reset_after)(raw, sigma, beta)
    d, n = np.asarray(d), np.asarray(n)
    rej, res = np.asarray(info.rejected), np.asarray(info.resets)
    np.testing.assert_allclose(d[:n1], c, rtol=1e-12)
    for i in range(reset_after - 1):
        assert rej[n1 + i] == 1 and res[n1 + i] == 0
        assert n[n1 + i] == i + 1
        np.testing.assert_allclose(d[n1 + i], c, rtol=1e-12)
    m = n1 + reset_after - 1
    assert rej[m] == 1 and res[m] == 1 and n[m] == 0
    assert d[m] == c + j
    np.testing.assert_allclose(d[m:], c + j, rtol=1e-12)
    assert np.all(rej[m + 1:] == 0)


N_LONG = 1000


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), p_out=st.floats(0.02, 0.1), level=st.floats(1.0, 10.0))
def test_outliers_suppressed_on_average(seed, p_out, level):
    """DESIGN noise model: Gaussian sigma 0.1 m plus NLOS-like outliers +U(0.3, 1.5) m with
    probability p_out, slowly varying true range, Algorithm 1 defaults (sigma* = 0.1,
    beta = 0.9, reset after 20). Over 1000 periods the mean error of the Algorithm 1 range
    is below a quarter of the outlier bias of the per-period raw mean (>= 0.018 m; the
    standard error of the filtered mean is ~0.0008 m, so the margin is > 5 SE), and its
    RMS error is below that raw mean's."""
    rng = np.random.default_rng(seed)
    n = N_LONG * R_PER_PERIOD
    t = np.arange(n) / 200.0
    true = level + 0.3 * np.sin(2 * np.pi * t / 20.0)
    out = (rng.random(n) < p_out) * rng.uniform(0.3, 1.5, n)
    raw = true + 0.1 * rng.standard_normal(n) + out
    dk, _, _ = jax_periods(20)(raw.reshape(N_LONG, R_PER_PERIOD), 0.1, 0.9)
    err = np.asarray(dk) - true.reshape(N_LONG, R_PER_PERIOD)[:, -1]
    raw_err = raw.reshape(N_LONG, R_PER_PERIOD).mean(1) - true.reshape(N_LONG, R_PER_PERIOD).mean(1)
    assert np.all(np.isfinite(err))
    assert abs(err.mean()) < 0.25 * raw_err.mean(), (err.mean(), raw_err.mean())
    assert np.sqrt(np.mean(err ** 2)) < np.sqrt(np.mean(raw_err ** 2))

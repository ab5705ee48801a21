"""Bad configuration raises a ValueError that names the field."""

import numpy as np
import pytest

from circumnav_jax.sim.scenario import Scenario, default_params, validate


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(n_agents=1), "n_agents"),
        (dict(n_agents=2.5), "n_agents"),
        (dict(dt=-0.1), "dt"),
        (dict(uwb_rate_hz=195.0), "uwb_rate_hz"),  # 19.5 raw samples per period
        (dict(uwb_rate_hz=5.0), "uwb_rate_hz"),  # less than one sample per period
        (dict(uwb_reset_after=0), "uwb_reset_after"),
        (dict(n_steps=1), "n_steps"),
        (dict(burn_in_s=1000.0), "burn_in_s"),
    ],
)
def test_bad_scenario_names_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Scenario(**kwargs)


def _with(params, group, **changes):
    return params._replace(**{group: getattr(params, group)._replace(**changes)})


@pytest.mark.parametrize(
    "group, changes, field",
    [
        ("noise", dict(uwb_sigma=-0.1), "uwb_sigma"),
        ("noise", dict(vio_sigma=-1e-3), "vio_sigma"),
        ("noise", dict(accel_sigma=np.nan), "accel_sigma"),
        ("noise", dict(uwb_outlier_prob=1.5), "uwb_outlier_prob"),
        ("noise", dict(uwb_outlier_low=2.0), "uwb_outlier_high"),
        ("filt", dict(a=0.0), "a"),
        ("filt", dict(a=1.0), "a"),
        ("filt", dict(a=np.array([0.1, 1.2])), "a"),  # a sweep axis with one bad point
        ("filt", dict(q=-np.ones(4)), "q"),
        ("filt", dict(q=np.ones(3)), "q"),
        ("filt", dict(sigma_star=np.array([0.025, 0.0, 0.002])), "sigma_star"),
        ("filt", dict(sigma_delta=np.array([-1e-3, 1e-3])), "sigma_delta"),
        ("filt", dict(rls_lambda=1.5), "rls_lambda"),
        ("uwb", dict(beta=1.0), "beta"),
        ("uwb", dict(sigma_star=0.0), "sigma_star"),
        ("traj", dict(period=0.0), "period"),
    ],
)
def test_bad_params_name_field(group, changes, field):
    p = _with(default_params(), group, **changes)
    with pytest.raises(ValueError, match=rf"Params\.{group}\.{field}"):
        validate(Scenario(), p)


def test_defaults_are_valid_and_match_design():
    sc, p = Scenario(), default_params()
    validate(sc, p)
    assert sc.uwb_ratio == 20 and sc.burn_in_steps == 300
    np.testing.assert_array_equal(p.filt.q, np.full(4, 2e-4))
    np.testing.assert_array_equal(p.filt.sigma_star, [0.025, 0.002, 0.002])
    np.testing.assert_array_equal(p.filt.sigma_delta, [0.002, 0.002])
    assert p.filt.a == 0.05 and p.uwb.beta == 0.9 and p.noise.uwb_sigma == 0.1

"""Orifice flow functions, Eqs. (2.7)-(2.16)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax.level_one._flow import choked_gamma, critical_ratio, flow_function, mass_flow

K = 1.4
R = 287.05


def test_critical_values_exact():
    assert critical_ratio(K) == pytest.approx(0.528282, abs=1e-6)
    assert choked_gamma(K) == pytest.approx(0.578704, abs=1e-6)


def test_continuous_at_critical_ratio():
    rc = critical_ratio(K)
    below = flow_function(rc - 1e-9, K)
    above = flow_function(rc + 1e-9, K)
    assert abs(float(above - below)) < 1e-8
    assert float(below) == pytest.approx(choked_gamma(K), rel=1e-6)
    # first derivative continuous: zero slope on both sides (gamma has its max at r_c)
    g = jax.grad(lambda r: flow_function(r, K))
    assert abs(float(g(rc + 1e-7))) < 1e-5
    assert float(g(rc - 1e-7)) == 0.0


def test_matches_printed_unchoked_law_outside_laminar_band():
    r = np.linspace(0.55, 0.99, 30)
    printed = np.sqrt(2 / (K - 1)) * r ** ((K + 1) / (2 * K)) * np.sqrt(r ** ((1 - K) / K) - 1)
    ours = np.asarray(flow_function(jnp.asarray(r), K))
    np.testing.assert_allclose(ours, printed, rtol=2e-3)
    r2 = np.linspace(0.55, 0.95, 30)
    p2 = np.sqrt(2 / (K - 1)) * r2 ** ((K + 1) / (2 * K)) * np.sqrt(r2 ** ((1 - K) / K) - 1)
    np.testing.assert_allclose(np.asarray(flow_function(jnp.asarray(r2), K)), p2, rtol=1e-4)


def test_zero_flow_at_zero_pressure_drop_and_finite_slope():
    md, _ = mass_flow(1e-5, 2e5, 300.0, 2e5, 300.0, K, R)
    assert float(md) == 0.0
    d = jax.grad(lambda pa: mass_flow(1e-5, pa, 300.0, 2e5, 300.0, K, R)[0])
    s_plus, s_zero = float(d(2e5 + 1.0)), float(d(2e5))
    assert np.isfinite(s_zero) and s_zero > 0
    assert s_plus == pytest.approx(s_zero, rel=1e-2)  # linear (laminar) near equality


def test_direction_and_antisymmetry():
    f_ab, t_ab = mass_flow(1e-5, 3e5, 295.0, 1e5, 400.0, K, R)
    f_ba, t_ba = mass_flow(1e-5, 1e5, 400.0, 3e5, 295.0, K, R)
    assert float(f_ab) > 0 and float(f_ab) == pytest.approx(-float(f_ba))
    assert float(t_ab) == 295.0 and float(t_ba) == 295.0  # upstream temperature carried


def test_choked_limit_value():
    # deep vacuum downstream: choked mass flow Cd A gamma* p sqrt(k / R T)
    cda, p, t = 2e-5, 5e5, 295.0
    md, _ = mass_flow(cda, p, t, 1e4, t, K, R)
    expect = cda * choked_gamma(K) * p * np.sqrt(K / (R * t))
    assert float(md) == pytest.approx(expect, rel=1e-12)


def test_no_nan_gradients_anywhere():
    g = jax.grad(lambda pa, pb: mass_flow(1e-5, pa, 300.0, pb, 300.0, K, R)[0], argnums=(0, 1))
    for pa, pb in [(1e5, 1e5), (1e5, 3e5), (3e5, 1e5), (0.0, 1e5), (2e5, 2e5 * 0.5283)]:
        ga, gb = g(pa, pb)
        assert np.isfinite(float(ga)) and np.isfinite(float(gb))

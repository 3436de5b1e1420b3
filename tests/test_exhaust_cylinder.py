"""In-cylinder and chamber back pressure (4.3)-(4.9), the plant, and the F_b fit (Fig 4.18)."""

import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as ep
from epvajax.level_one._flow import choked_gamma
from epvajax.units import PSI
from epvajax.exhaust._cylinder import (
    blowdown_gas,
    cylinder_volume,
    gas_rate,
    gas_state,
    piston_position,
)
from epvajax.exhaust._piecewise import fit_segments
from epvajax.exhaust._settings import default_settings

S = default_settings()
P = ep.default_params("exhaust")


def test_slider_crank_and_clearance_volume():
    assert float(piston_position(0.0, S)) == pytest.approx(0.0, abs=1e-15)
    assert float(piston_position(np.pi, S)) == pytest.approx(2 * 52.9e-3, rel=1e-12)
    # compression ratio from the clearance volume
    assert float(cylinder_volume(np.pi, S) / cylinder_volume(0.0, S)) == pytest.approx(9.8)
    # bore area 6.39e-3 m^2 (the print's 0.0401 m^2 is wrong)
    assert float(S.a_cyl) == pytest.approx(6.39e-3, rel=1e-3)
    # the corrected root: at 90 deg, s = r (1 + L/r - sqrt((L/r)^2 - 1))
    lr = 169.2 / 52.9
    assert float(piston_position(np.pi / 2, S)) == pytest.approx(52.9e-3 * (1 + lr - np.sqrt(lr**2 - 1)))


def test_closed_cylinder_is_isentropic_and_blowdown_is_choked_at_evo():
    omega = 4 * np.pi / 0.2
    gas = blowdown_gas(jnp.asarray(55 * PSI), P.dt1, jnp.asarray(omega), P, S)
    p0, t0, v0 = gas_state("blowdown", gas.m0, P.dt1, gas, P, S)
    assert float(p0) == pytest.approx(P.p_atm + 55 * PSI)
    # valve shut: no flow; 10 ms later P V^k is unchanged and V has grown
    dm, _ = gas_rate("blowdown", gas.m0, 0.0, P.dt1, gas, P, S)
    assert float(dm) == 0.0
    p1, t1, v1 = gas_state("blowdown", gas.m0, P.dt1 + 10e-3, gas, P, S)
    assert float(v1) > float(v0)
    assert float(p1 * v1**S.gas_k) == pytest.approx(float(p0 * v0**S.gas_k), rel=1e-12)
    # open 2 mm: choked (P0/P_atm = 3.7 > 1.83), Eq. (4.3)-(4.4)
    x = 2e-3
    dm, _ = gas_rate("blowdown", gas.m0, x, P.dt1, gas, P, S)
    expect = (S.cd_ex * 2 * np.pi * P.r_valve * x * choked_gamma(S.gas_k) * p0
              * np.sqrt(S.gas_k / (S.gas_r * S.t_evo)))  # fmt: skip
    assert float(-dm) == pytest.approx(float(expect), rel=1e-10)


def test_fit_segments_recovers_a_continuous_piecewise_line():
    x = np.linspace(0, 12e-3, 300)
    p_true = np.array([-1e4, -3e4, -2e4])
    q1 = 450.0
    f = np.where(x <= 2e-3, q1 + p_true[0] * x,
                 np.where(x <= 8e-3, q1 + p_true[0] * 2e-3 + p_true[1] * (x - 2e-3),
                          q1 + p_true[0] * 2e-3 + p_true[1] * 6e-3 + p_true[2] * (x - 8e-3)))  # fmt: skip
    p, q = fit_segments(x, f)
    np.testing.assert_allclose(np.asarray(p), p_true, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(p * 2e-3 + q)[0], q1 + p_true[0] * 2e-3, rtol=1e-10)
    # continuity at the breaks
    pa, qa = np.asarray(p), np.asarray(q)
    assert pa[0] * 2e-3 + qa[0] == pytest.approx(pa[1] * 2e-3 + qa[1])
    assert pa[1] * 8e-3 + qa[1] == pytest.approx(pa[2] * 8e-3 + qa[2])

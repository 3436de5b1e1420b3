"""Gradients (both adjoints) against finite differences, and the SciPy export."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as e

P = e.default_params()
# 24 ms period: opening, early release, venting and the damped return in 600 samples.
OP = e.OperatingPoint(30.0, 24.0, 0.30, 5.0)
NAMES = ("c_f", "cd_in", "cd_out", "alpha_p")
TOL = 1e-10  # tight solver tolerances: differences through an adaptive solver are noise-limited


def _loss_fn(adjoint):
    ref = e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.65, cd_out=0.7, alpha_p=0.85), OP).lift

    def loss(x):
        p = e.replace_params(P, **dict(zip(NAMES, x)))
        tr = e.simulate(p, OP, adjoint=adjoint, rtol=TOL, atol=TOL)
        return jnp.mean((tr.lift - ref) ** 2) * 1e6  # mm^2

    return loss


@pytest.mark.slow
def test_gradients_match_central_differences_in_both_modes():
    x0 = jnp.array([float(getattr(P, n)) for n in NAMES])
    g_rev = jax.jit(jax.grad(_loss_fn("reverse")))(x0)
    g_fwd = jax.jit(jax.jacfwd(_loss_fn("forward")))(x0)
    value = jax.jit(_loss_fn(None))
    fd = []
    for i in range(len(NAMES)):
        h = 1e-3 * float(x0[i])
        fd.append((float(value(x0.at[i].add(h))) - float(value(x0.at[i].add(-h)))) / (2 * h))
    fd = np.array(fd)
    assert np.all(np.isfinite(np.asarray(g_rev))) and np.all(np.abs(fd) > 1e-4)
    np.testing.assert_allclose(np.asarray(g_rev), fd, rtol=2e-3)
    np.testing.assert_allclose(np.asarray(g_fwd), fd, rtol=2e-3)
    np.testing.assert_allclose(np.asarray(g_fwd), np.asarray(g_rev), rtol=2e-3)


def test_export_ode_interface():
    ode = e.export_ode(P, OP)
    assert ode.y0.dtype == np.float64 and ode.y0.shape == (e.N_STATES,)
    assert ode.t0 == 0.0 and ode.t1 == pytest.approx(0.024)
    np.testing.assert_allclose(ode.jump_times, [0.005, 0.0072, 0.0122])
    assert ode.lift_index == e.LIFT_INDEX and ode.state_names[ode.lift_index] == "y"
    f = ode.fun(0.001, ode.y0)
    assert f.shape == ode.y0.shape and np.all(np.isfinite(f))
    jac = ode.jac(0.001, ode.y0)
    assert jac.shape == (e.N_STATES, e.N_STATES) and np.all(np.isfinite(jac))


def test_scipy_integration_agrees_with_simulate():
    ode = e.export_ode(P, OP)
    tr = e.simulate(P, OP, rtol=1e-8, atol=1e-8)
    t = np.asarray(tr.t)
    y, nfev = e.solve_ivp_restarting(ode, t, method="LSODA", rtol=1e-8, atol=1e-8)
    lift = y[ode.lift_index]
    assert np.all(np.isfinite(lift)) and nfev > 0
    assert np.max(np.abs(lift - np.asarray(tr.lift))) < 2e-6  # 2 um on a 5 mm lift
    assert np.max(lift) == pytest.approx(float(np.max(tr.lift)), rel=1e-3)

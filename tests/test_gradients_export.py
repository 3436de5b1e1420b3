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


# ~21 s (the level-one model under the held-step reverse pass): slow tier; the
# adjoint's logic is covered on stand-ins in tests/test_adjoint_standin.py.
@pytest.mark.slow
def test_level_one_reverse_mode_matches_central_differences():
    """The level-one wiring of the stored-step adjoint (scaled state, segment commands):
    d loss / d c_f by jax.grad (adjoint="reverse", default tolerance) against central
    differences of tight solves, one period. The adjoint's own logic is checked on a
    stand-in in tests/test_adjoint_standin.py, both modes on the level-one model in the
    slow tests below."""
    ref = e.simulate(e.replace_params(P, c_f=70.0), OP).lift

    def loss(c_f, adjoint=None, tol=1e-6):
        tr = e.simulate(e.replace_params(P, c_f=c_f), OP, adjoint=adjoint, rtol=tol, atol=tol)
        return jnp.nanmean((tr.lift - ref) ** 2) * 1e6

    g = float(jax.jit(jax.grad(lambda c: loss(c, "reverse")))(jnp.asarray(80.0)))
    tight = jax.jit(lambda c: loss(c, None, TOL))
    h = 0.05  # N s/m
    fd = (float(tight(jnp.asarray(80.0 + h))) - float(tight(jnp.asarray(80.0 - h)))) / (2 * h)
    assert abs(fd) > 1e-4
    # the discrete derivative of the rtol-1e-6 solve: 1.2e-3 from the tight differences
    np.testing.assert_allclose(g, fd, rtol=1e-2)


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


@pytest.mark.slow  # three compilations of the level-one solve: 20-45 s
def test_simulate_takes_a_diffrax_adjoint_that_cannot_be_hashed():
    """``diffrax.BacksolveAdjoint`` (it carries a dict, so it cannot be a static argument of
    the jitted solves) runs in ``simulate`` and ``simulate_matrix``, and gives the plain
    solve's values (the same steps)."""
    import diffrax

    tr = e.simulate(P, OP, adjoint=diffrax.BacksolveAdjoint())
    plain = np.asarray(e.simulate(P, OP).lift)
    np.testing.assert_allclose(np.asarray(tr.lift), plain, rtol=0, atol=1e-15)
    assert int(tr.result) == 0
    m = e.simulate_matrix(P, [OP], adjoint=diffrax.BacksolveAdjoint())
    np.testing.assert_allclose(np.asarray(m.lift[0]), plain, rtol=0, atol=1e-15)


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


@pytest.mark.check
def test_reverse_adjoint_equals_diffrax_checkpointed_adjoint():
    """The stored-step discrete adjoint over the value solve's own steps (adjoint="reverse",
    sensitivity_error_control=False) is the gradient of the same computed trace as
    diffrax's RecursiveCheckpointAdjoint: equal to rounding, alone and under vmap
    (simulate_matrix)."""
    import diffrax

    x0 = jnp.array([float(getattr(P, n)) for n in NAMES])
    ref = e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.65, cd_out=0.7, alpha_p=0.85), OP).lift

    def loss(x, adjoint):
        p = e.replace_params(P, **dict(zip(NAMES, x)))
        tr = e.simulate(p, OP, adjoint=adjoint, sensitivity_error_control=False)
        return jnp.mean((tr.lift - ref) ** 2) * 1e6

    g_new = jax.jit(jax.grad(lambda x: loss(x, "reverse")))(x0)
    g_rca = jax.jit(jax.grad(lambda x: loss(x, diffrax.RecursiveCheckpointAdjoint())))(x0)
    assert np.all(np.abs(np.asarray(g_rca)) > 1e-4)
    np.testing.assert_allclose(np.asarray(g_new), np.asarray(g_rca), rtol=1e-9)

    ops = [OP, e.OperatingPoint(40.0, 24.0, 0.30, 3.0)]

    def mloss(cf, adjoint):
        tr = e.simulate_matrix(e.replace_params(P, c_f=cf), ops, adjoint=adjoint,
                               sensitivity_error_control=False)
        return jnp.nansum(tr.lift**2) * 1e6

    m_new = jax.grad(lambda c: mloss(c, "reverse"))(80.0)
    m_rca = jax.grad(lambda c: mloss(c, diffrax.RecursiveCheckpointAdjoint()))(80.0)
    assert abs(float(m_rca)) > 1.0
    np.testing.assert_allclose(float(m_new), float(m_rca), rtol=1e-9)


@pytest.mark.check
def test_reverse_mode_switching_time_derivative():
    """jax.grad with respect to the lag (a solenoid edge) in reverse mode: the discrete
    sensitivity the batched solver propagates in forward mode, and central differences."""
    drive0 = OP.drive()
    ref = e.simulate(e.replace_params(P, c_f=70.0), OP).lift
    n = ref.shape[0]

    def loss(lag, adjoint):
        d = type(drive0)(drive0.supply, drive0.oil, drive0.period, drive0.on_time, lag)
        tr, _ = e.simulate_cycle(P, d, e.rest_state(P, d), n, adjoint=adjoint, rtol=TOL, atol=TOL)
        return jnp.nanmean((tr.lift - ref) ** 2) * 1e6

    lag0 = float(drive0.lag)
    g_rev = float(jax.jit(jax.grad(lambda lag: loss(lag, "reverse")))(lag0))
    g_fwd = float(jax.jit(jax.jacfwd(lambda lag: loss(lag, "forward")))(lag0))
    value = jax.jit(lambda lag: loss(lag, None))
    h = 1e-6  # 1 us on a 5 ms lag
    fd = (float(value(lag0 + h)) - float(value(lag0 - h))) / (2 * h)
    assert abs(fd) > 1.0
    np.testing.assert_allclose(g_rev, fd, rtol=2e-3)
    # the two solvers take their own step sequences (diffrax's jump clipping, the batched
    # solver's segments): their discrete sensitivities agree to ~3e-4 at this tolerance
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-3)


@pytest.mark.check
def test_reverse_mode_over_two_periods_matches_central_differences():
    """Over two periods (jumps at the period boundary as well): the stored-step adjoint
    against central differences."""
    ref = e.simulate(e.replace_params(P, c_f=70.0), OP, cycles=2).lift

    def loss(cf, adjoint):
        tr = e.simulate(e.replace_params(P, c_f=cf), OP, cycles=2, adjoint=adjoint,
                        rtol=1e-9, atol=1e-9)
        return jnp.mean((tr.lift - ref) ** 2) * 1e6

    g = float(jax.grad(lambda c: loss(c, "reverse"))(80.0))
    value = jax.jit(lambda c: loss(c, None))
    h = 0.1
    fd = (float(value(80.0 + h)) - float(value(80.0 - h))) / (2 * h)
    assert abs(fd) > 1e-3
    np.testing.assert_allclose(g, fd, rtol=2e-4)

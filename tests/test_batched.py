"""The batched segment solver (``epvajax._solver.solve_segments``): accuracy, batching,
budgets, switching-time derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as e
from epvajax import Drive
from epvajax._solver import solve_segments

P = e.default_params("chapter2")


def _oscillator(y, lane, seg):
    """y'' = -w^2 y with a per-segment frequency (piecewise autonomous, as the model)."""
    w = seg[0]
    return jnp.stack([y[1], -(w**2) * y[0]])


def test_piecewise_oscillator_matches_exact_solution():
    # two lanes, three segments each with its own frequency; edges differ per lane
    edges = jnp.array([[0.0, 0.3, 0.7, 1.0], [0.0, 0.5, 0.5, 1.2]])  # lane 2: a zero-length segment
    w = jnp.array([[[3.0], [7.0], [1.5]], [[2.0], [9.0], [4.0]]])
    y0 = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    dt = 0.01
    n = 121
    ys, yend, result, steps = solve_segments(
        _oscillator, y0, edges, jnp.zeros(2), w, n, dt, rtol=1e-10, atol=1e-12, max_steps=4000
    )
    assert np.all(np.asarray(result) == 0)

    def exact(lane, t):
        y = np.asarray(y0[lane], dtype=float)
        e_ = np.asarray(edges[lane])
        for k in range(3):
            a, b = e_[k], e_[k + 1]
            if t <= a:
                break
            tau = min(t, b) - a
            om = float(w[lane, k, 0])
            c, s = np.cos(om * tau), np.sin(om * tau)
            y = np.array([c * y[0] + s * y[1] / om, -om * s * y[0] + c * y[1]])
        return y

    for lane in (0, 1):
        t_end = float(edges[lane, -1])
        for j in range(0, n, 7):
            t = j * dt
            if t > t_end + 1e-12:
                continue
            np.testing.assert_allclose(np.asarray(ys[lane, j]), exact(lane, t), atol=2e-8)
        np.testing.assert_allclose(np.asarray(yend[lane]), exact(lane, t_end), atol=2e-8)


def _oscillator_terms(y, lane, seg):
    """The same field term by term (the solver's one-lane forward-mode component layout)."""
    w = seg[0]
    return (y[1], -(w**2) * y[0])


@pytest.mark.slow  # 15 s, the longest of the default run
def test_one_lane_jvp_in_the_component_layout():
    # One lane: with field_terms the values are the block layout's, bit for bit, and the
    # forward-mode tangent (integrated term by term) is the exact sensitivity.
    edges = jnp.array([[0.0, 0.3, 0.7, 1.0]])
    y0 = jnp.array([[1.0, 0.0]])
    n, dt = 101, 0.01

    def solve(w, y0, terms, control=True):
        return solve_segments(
            _oscillator, y0, edges, jnp.zeros(1), w, n, dt, rtol=1e-10, atol=1e-12,
            max_steps=4000, field_terms=_oscillator_terms if terms else None,
            sensitivity_error_control=control,
        )

    w = jnp.array([[[3.0], [7.0], [1.5]]])
    plain = solve(w, y0, False)
    fast = solve(w, y0, True)
    for a, b in zip(plain, fast):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    dw = jnp.array([[[0.0], [1.0], [0.0]]])  # d/d of the middle segment's frequency
    dy0 = jnp.array([[0.3, -0.2]])
    _, (t_ys, t_end) = jax.jvp(lambda w, y: solve(w, y, True)[:2], (w, y0), (dw, dy0))
    _, (b_ys, b_end) = jax.jvp(lambda w, y: solve(w, y, False)[:2], (w, y0), (dw, dy0))
    # the two layouts differ only in rounding: same steps, same tangent to 1e-10
    np.testing.assert_allclose(np.asarray(t_ys), np.asarray(b_ys), rtol=0, atol=1e-10)
    # against central differences of the exact solution at the end
    def exact_end(om2, y):
        y = np.asarray(y, dtype=float)
        for om, tau in ((3.0, 0.3), (om2, 0.4), (1.5, 0.3)):
            c, s = np.cos(om * tau), np.sin(om * tau)
            y = np.array([c * y[0] + s * y[1] / om, -om * s * y[0] + c * y[1]])
        return y

    eps = 1e-6
    y0n = np.asarray(y0[0])
    dy0n = np.asarray(dy0[0])
    fd = (exact_end(7.0 + eps, y0n + eps * dy0n) - exact_end(7.0 - eps, y0n - eps * dy0n)) / (
        2 * eps
    )
    np.testing.assert_allclose(np.asarray(t_end[0]), fd, rtol=1e-7, atol=1e-8)
    # and under jax.jacfwd (the tangents batched) the same columns; with the tangents in
    # the error norm jacfwd's three tangents and jvp's one take different steps (they then
    # differ at the tolerance, 1.6e-12 here), so this compares the value solve's steps
    jac = jax.jacfwd(lambda w: solve(w, y0, True, False)[1])(w)
    np.testing.assert_allclose(
        np.asarray(jac[0, :, 0, 1, 0]), np.asarray(jax.jvp(
            lambda w: solve(w, y0, True, False)[1], (w,), (dw,))[1][0]), rtol=0, atol=1e-12
    )
    # jax.linearize (optimistix's solvers use it) works, with the same tangent
    end, lin = jax.linearize(lambda w: solve(w, y0, True)[1], w)
    np.testing.assert_array_equal(np.asarray(end), np.asarray(plain[1]))
    np.testing.assert_allclose(np.asarray(lin(dw)), np.asarray(
        jax.jvp(lambda w: solve(w, y0, True)[1], (w,), (dw,))[1]), rtol=0, atol=1e-12)


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_step_budget_is_reported_not_raised():
    op = e.OperatingPoint(30, 24, 0.3, 5.0)
    tr = e.simulate(P, op, adjoint="forward", max_steps=40)
    assert int(tr.result) == 1
    with pytest.raises(e.EpvaError, match="failed"):
        e.check_trace(tr, "30 psi")


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_per_run_parameters_equal_separate_runs():
    op = e.OperatingPoint(30, 24, 0.3, 5.0)
    drives = e.stack_drives([op, op])
    cf = jnp.array([60.0, 110.0])
    batched = e.replace_params(P, c_f=cf)
    tr, yend = e.simulate_batch(batched, drives)
    assert tr.lift.shape == (2, 600) and yend.shape[0] == 2
    peaks = []
    for k in range(2):
        one = e.simulate(e.replace_params(P, c_f=float(cf[k])), op, adjoint="forward")
        np.testing.assert_allclose(np.asarray(tr.lift[k]), np.asarray(one.lift), atol=5e-7)
        peaks.append(float(jnp.max(one.lift)))
    assert peaks[0] > peaks[1] + 1e-4  # the damping matters: the runs really differ


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_zero_lag_and_full_period_segments():
    # lag 0 (solenoids together) and lag + on = period: zero-length segments
    ops = [e.OperatingPoint(30, 24, 0.3, 0.0), e.OperatingPoint(40, 24, 0.6, 9.6)]
    mat = e.simulate_matrix(P, ops)
    assert np.all(np.asarray(mat.result) == 0)
    for k, op in enumerate(ops):
        ref = e.simulate(P, op)
        n = ref.lift.shape[0]
        np.testing.assert_allclose(np.asarray(mat.lift[k, :n]), np.asarray(ref.lift), atol=1e-6)


@pytest.mark.slow
def test_switching_time_derivatives_match_finite_differences():
    """d/d lag and d/d on_time are propagated (the diffrax path gives zero for them)."""
    op = e.OperatingPoint(30, 24, 0.3, 5.0)
    d0 = op.drive()
    tol = 1e-10

    def loss(x):
        d = Drive(d0.supply, d0.oil, d0.period, x[1], x[0])
        tr = e.simulate(e.replace_params(P, c_f=x[2]), d, adjoint="forward", rtol=tol, atol=tol)
        return jnp.sum(tr.lift[::10] ** 2) * 1e6

    x0 = jnp.array([float(d0.lag), float(d0.on_time), float(P.c_f)])
    jac = np.asarray(jax.jacfwd(loss)(x0))
    for i, h in enumerate((1e-6, 1e-6, 1e-3)):
        xp = x0.at[i].add(h)
        xm = x0.at[i].add(-h)
        fd = (float(loss(xp)) - float(loss(xm))) / (2 * h)
        assert abs(jac[i]) > 1.0  # each input moves the loss
        assert abs(jac[i] / fd - 1.0) < 2e-3, (i, jac[i], fd)

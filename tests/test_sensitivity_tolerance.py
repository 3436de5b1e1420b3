"""Derivatives a user can trust at every tolerance: the error-controlled forward
sensitivities of the batched solver (``solve_segments(..., sensitivity_error_control=)``)
and the fit's finite-difference probe of its Jacobian; reverse mode over held steps
(``stored_step_solve(..., held_steps=)``, the default of ``simulate(...,
adjoint="reverse")``: the forward pass steps with a tangent in the error norm).

Fast: the tangents' error ratio (scaling, worst tangent, non-finite); the probe on a
stand-in residual with a deliberately wrong Jacobian. Slow: a stiff stand-in whose state
sits at an exact fixed point (its error estimate is zero, so without tangent control the
steps grow far past the stiff mode's stability limit and the tangent explodes); forward
and reverse against central differences over three bench cycles of the level-one model
(the full sweep of tolerances:
``experiments/solver_checks/forward_sensitivity_tolerance.py``, docs/RESULTS.md).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as e
from epvajax._solver import solve_segments
from epvajax._solver._rk import _LAYOUTS, _sensitivity_error_ratio
from fitting._probe import PROBE_FACTOR, check_columns, column_disagreement, probe_columns

L_STIFF = 2.0e3  # 1/s, the stiff mode's rate
T_END = 0.25  # s


def _stiff(y, lane, seg):
    """x' = -x (slow, sets the state's steps); z' = -L (z - c p), z from its equilibrium."""
    c = lane
    return jnp.stack([-y[0], -L_STIFF * (y[1] - c)])


def _solve(c, control, rtol=1e-6):
    y0 = jnp.stack([jnp.ones(1), jax.lax.stop_gradient(c)], axis=1)  # z0 = c, tangent 0
    return solve_segments(_stiff, y0, jnp.array([[0.0, T_END]]), c, jnp.zeros((1, 1, 1)), 26,
                          0.01, rtol=rtol, atol=rtol, max_steps=4000,
                          sensitivity_error_control=control)


def test_sensitivity_error_ratio_scales_each_tangent_and_takes_the_worst():
    lay = _LAYOUTS[False]
    s = jnp.zeros((2, 3, 1))  # k = 2 tangents, n = 3, B = 1
    err = jnp.zeros((2, 3, 1)).at[1, 0, 0].set(3e-6)
    ratio = _sensitivity_error_ratio(lay, s, s, err, 1e-6, jnp.array([1e-6, 1e-6]))
    np.testing.assert_allclose(np.asarray(ratio), [3.0 / np.sqrt(3.0)], rtol=1e-12)
    # a looser absolute tolerance for that tangent (CVODES atol / pbar) lowers its ratio
    ratio = _sensitivity_error_ratio(lay, s, s, err, 1e-6, jnp.array([1e-6, 1e-5]))
    np.testing.assert_allclose(np.asarray(ratio), [0.3 / np.sqrt(3.0)], rtol=1e-12)
    bad = err.at[0, 2, 0].set(jnp.nan)
    assert np.isinf(np.asarray(_sensitivity_error_ratio(lay, s, bad, err, 1e-6,
                                                        jnp.ones(2))))[0]


@pytest.mark.slow  # two compilations of the augmented solve: about 10 s
def test_stiff_tangent_is_right_only_with_error_control():
    c = jnp.array([0.5])
    exact = 1.0 - np.exp(-L_STIFF * T_END)  # dz/dc at T_END: c (1 - exp(-L t))' = 1 - e^-Lt
    (_, y_on, _, _), (_, d_on, _, _) = jax.jvp(lambda c: _solve(c, True), (c,), (1.0 * c,))
    (_, y_off, _, _), (_, d_off, _, _) = jax.jvp(lambda c: _solve(c, False), (c,), (1.0 * c,))
    np.testing.assert_array_equal(np.asarray(y_on), np.asarray(y_off))  # values unchanged
    np.testing.assert_allclose(float(d_on[0, 1]) / float(c[0]), exact, rtol=1e-4)
    # without tangent control the steps follow the slow mode only, far past 3.3 / L
    assert not abs(float(d_off[0, 1]) / float(c[0]) - exact) < 1e-2


def _linear_residuals(u):
    a = np.array([[1.0, 2.0], [0.5, -1.0], [3.0, 0.0]])
    return a @ u + 0.1 * u[0] ** 2


def test_probe_passes_a_right_jacobian_and_names_a_wrong_column():
    u = np.array([0.3, -0.2])
    r = _linear_residuals(u)
    jac = np.array([[1.0 + 0.2 * u[0], 2.0], [0.5 + 0.2 * u[0], -1.0], [3.0 + 0.2 * u[0], 0.0]])
    cols, probes = probe_columns(_linear_residuals, u, r, jac, np.eye(2))
    check_columns(cols, probes, ["a", "b"], "test")  # passes
    assert max(column_disagreement(c, p) for c, p in zip(cols, probes)) < 1.01
    wrong = jac.copy()
    wrong[:, 1] *= 1e3
    cols, probes = probe_columns(_linear_residuals, u, r, wrong, np.eye(2))
    with pytest.raises(e.EpvaError, match=r"column for b is .*x off .*rtol 1e-08"):
        check_columns(cols, probes, ["a", "b"], "batched solver, rtol 1e-08")
    nan = jac.copy()
    nan[0, 0] = np.nan
    cols, probes = probe_columns(_linear_residuals, u, r, nan, np.eye(2))
    with pytest.raises(e.EpvaError, match="column for a is not finite"):
        check_columns(cols, probes, ["a", "b"], "test")
    # 5x off passes the 10x test, 20x does not (both ways)
    p = np.array([1.0, 2.0])
    assert column_disagreement(5.0 * p, p) < PROBE_FACTOR < column_disagreement(20.0 * p, p)
    assert column_disagreement(p / 20.0, p) > PROBE_FACTOR


P = e.default_params("bench")
OP = e.OperatingPoint(80.0, 24.0, 0.25, 5.0)
BUDGET = e.level_one.step_budget(3, 1e-11, 1e-11)
#: Reverse mode over plain steps (``sensitivity_error_control=False``) is not asserted: it
#: blows up at 1e-5 along this direction; over held steps (the default, docs/MODEL.md
#: "Integration") it is, below.


def _loss(x, rtol, adjoint):
    p = e.replace_params(P, c_f=80.0 * x[0], cd_in=P.cd_in * x[1])
    tr = e.simulate(p, OP, cycles=3, rtol=rtol, atol=rtol, adjoint=adjoint, max_steps=BUDGET)
    return jnp.sum(tr.lift**2)


X0 = jnp.array([1.02, 1.02])
V = jnp.array(np.random.default_rng(3).normal(size=2))


@functools.cache
def _central_difference(h=2e-3):
    """The derivative of ``_loss`` at X0 along V by central differences at rtol 1e-11."""
    return float(_loss(X0 + h * V, 1e-11, "reverse") - _loss(X0 - h * V, 1e-11, "reverse")) / (
        2 * h)


def test_held_step_directions_are_relative_and_span_the_leaves():
    from epvajax._solver._held_steps import tangent_directions

    leaves = [jnp.asarray(80.0), jnp.array([0.5, 0.0])]
    (one,) = tangent_directions(leaves, "one")
    w = np.concatenate([np.ravel(np.asarray(v) / np.where(np.asarray(x) == 0, 1.0, x))
                        for v, x in zip(one, leaves)])
    assert np.max(np.abs(w)) == 1.0 and np.all(np.abs(w) >= 0.5)  # |v| / |x| <= 1
    each = tangent_directions(leaves, "each")
    assert len(each) == 3  # one per scalar, each nonzero in one place only
    flat = np.array([np.concatenate([np.ravel(np.asarray(v)) for v in d]) for d in each])
    assert np.count_nonzero(flat) == 3 and np.all(np.count_nonzero(flat, axis=1) == 1)
    with pytest.raises(ValueError, match="held-step directions"):
        tangent_directions(leaves, "all")


@pytest.mark.parametrize("control, held", [(True, "one"), (False, None)])
def test_reverse_mode_steps_with_a_tangent_in_the_norm_unless_told_not_to(monkeypatch,
                                                                          control, held):
    """``simulate``'s reverse mode (the default adjoint) builds its solve over held steps
    by default and over the value solve's plain steps with
    ``sensitivity_error_control=False`` (the wiring, at trace time; what held steps do is
    checked on the stiff stand-in below and over bench cycles in the slow tier)."""
    from epvajax.level_one import _simulate

    seen, real = [], _simulate.stored_step_solve

    def spy(*args, held_steps=None, **kw):
        seen.append(held_steps)
        return real(*args, held_steps=held_steps, **kw)

    monkeypatch.setattr(_simulate, "stored_step_solve", spy)
    op = e.OperatingPoint(40.0, 24.0, 0.30, 5.0)
    # a step budget of its own, so that the jitted solve is traced here, not taken from a cache
    jax.make_jaxpr(lambda: e.simulate(P, op, max_steps=4321 + control,
                                      sensitivity_error_control=control).lift)()
    assert seen == [held]


def _stiff_t(t, u, args):
    return _stiff(u, args[0]["c"], None)


@pytest.mark.slow  # one compilation of the held-step solve and its backward pass
def test_held_steps_keep_the_adjoint_of_a_stiff_mode_at_rest_right():
    """Reverse mode over steps chosen with a tangent in the error norm
    (``stored_step_solve(..., held_steps="one")``): dz(T)/dc = 1 - exp(-L T), where the
    plain steps (the state's error only) explode the discrete adjoint (asserted in
    tests/test_adjoint_standin.py, on the same stand-in)."""
    from epvajax._solver import stored_step_solve

    exact = 1.0 - np.exp(-L_STIFF * T_END)

    def grad(kind):
        solve = stored_step_solve(_stiff_t, lambda u, a, cmd: _stiff_t(0.0, u, a),
                                  lambda ts, a: ts[..., None], 4000, held_steps=kind)

        def z_end(c):
            u0 = jnp.stack([1.0, jax.lax.stop_gradient(c)])
            _, u_end, _, n = solve({"c": c}, {}, u0, jnp.zeros(1), jnp.array([0.5 * T_END]),
                                   jnp.asarray(T_END), jnp.asarray(1e-6), jnp.asarray(1e-6))
            return u_end[1], n

        return jax.grad(z_end, has_aux=True)(jnp.asarray(0.5))

    g_held, n_held = grad("one")
    np.testing.assert_allclose(float(g_held), exact, rtol=1e-5)
    # the tangent's error keeps h L near Tsit5's limit 3.3: about L T / 3 steps (the
    # plain steps: about 12)
    assert 0.2 * L_STIFF * T_END < int(n_held) < L_STIFF * T_END


#: Every tolerance of the bench check (docs/RESULTS.md "Error-controlled sensitivities").
RTOLS_ALL = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


@pytest.mark.slow  # two modes at six tolerances: about 75 s on the idle 2-core machine
def test_jvp_and_held_vjp_agree_with_central_differences_at_every_tolerance():
    """Forward mode's JVP and reverse mode's VJP (both with their default error control)
    along the mixed direction,
    over three bench cycles, at rtol 1e-5 .. 1e-10: each within 1e-2 of the central
    difference of a tight solve and of each other, and closer from 1e-8 on than at 1e-5."""
    fd = _central_difference()
    grad = jax.jit(jax.grad(_loss), static_argnums=2)
    err_fwd, err_rev = [], []
    for rtol in RTOLS_ALL:
        jvp = float(jax.jvp(lambda x: _loss(x, rtol, "forward"), (X0,), (V,))[1])
        vjp = float(jnp.dot(grad(X0, rtol, "reverse"), V))
        assert abs(jvp - fd) < 1e-2 * abs(fd), (rtol, "forward", jvp, fd)
        assert abs(vjp - fd) < 1e-2 * abs(fd), (rtol, "reverse", vjp, fd)
        assert abs(jvp - vjp) < 1e-2 * abs(fd), (rtol, jvp, vjp)
        err_fwd.append(abs(jvp - fd))
        err_rev.append(abs(vjp - fd))
    assert max(err_fwd[3:]) <= err_fwd[0], err_fwd
    assert max(err_rev[3:]) <= err_rev[0], err_rev

"""The stored-step discrete adjoint on a cheap stand-in: a forced, damped oscillator whose
force switches off at a time ``lag`` (one segment edge).

The solver layer knows no model, so its reverse-mode logic (sample cotangents gathered per
step, the backward loop over the recorded Tsit5 steps, the cotangent of a switching time)
is checked here in a fraction of a second per solve; the level-one versions of these
checks are in tests/test_gradients_export.py (slow tier).
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax._solver import diffrax_solve, stored_step_solve

T1 = 0.05  # s
TS = jnp.linspace(0.0, T1, 201)
MAX_STEPS = 2048


def _cmd(t, drive):
    return jnp.where(t < drive["lag"], 1.0, 0.0)


def field_t(t, u, args):
    """u = (x, v): x'' = -k x - c x' + f cmd(t)."""
    params, drive = args
    return jnp.stack([u[1], -params["k"] * u[0] - params["c"] * u[1]
                      + params["f"] * _cmd(t, drive)])


def field_seg(u, args, cmd):
    params, _ = args
    return jnp.stack([u[1], -params["k"] * u[0] - params["c"] * u[1] + params["f"] * cmd[0]])


def segment_arg(ts, args):
    return _cmd(ts, args[1])[..., None]


SOLVE = stored_step_solve(field_t, field_seg, segment_arg, MAX_STEPS)
PARAMS = {"k": jnp.asarray(4.0e4), "c": jnp.asarray(40.0), "f": jnp.asarray(400.0)}
DRIVE = {"lag": jnp.asarray(0.012)}
U0 = jnp.array([0.0, 0.0])


def loss_stored(params, drive, u0, rtol=1e-8):
    us, u_end, result, _ = SOLVE(params, drive, u0, TS, drive["lag"][None], jnp.asarray(T1),
                                 jnp.asarray(rtol), jnp.asarray(rtol))
    return jnp.sum(us[:, 0] ** 2) + u_end[1] ** 2, result


def loss_diffrax(params, drive, u0, rtol=1e-8, cap=False):
    sol = diffrax_solve(field_t, (params, drive), u0, T1, TS, drive["lag"][None], rtol, rtol,
                        MAX_STEPS, stability_cap=cap)
    us, u_end = sol.ys
    return jnp.sum(us[:, 0] ** 2) + u_end[-1, 1] ** 2


def test_values_are_the_diffrax_solve():
    (value, result) = jax.jit(loss_stored)(PARAMS, DRIVE, U0)
    assert int(result) == 0
    np.testing.assert_allclose(float(value), float(jax.jit(loss_diffrax)(PARAMS, DRIVE, U0)),
                               rtol=1e-13)


def test_parameter_and_initial_state_gradients_equal_diffrax_checkpointed_adjoint():
    """The discrete adjoint of the recorded steps is the gradient of the computed trace, as
    diffrax's RecursiveCheckpointAdjoint (which recomputes the steps) gives it."""
    u0 = jnp.array([1e-3, 0.0])
    g_new = jax.jit(jax.grad(lambda p, u: loss_stored(p, DRIVE, u)[0], argnums=(0, 1)))(
        PARAMS, u0)
    g_rca = jax.jit(jax.grad(lambda p, u: loss_diffrax(p, DRIVE, u), argnums=(0, 1)))(
        PARAMS, u0)
    for a, b in zip(jax.tree.leaves(g_new), jax.tree.leaves(g_rca)):
        assert abs(float(jnp.max(jnp.abs(b)))) > 0.0
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=0.0)


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_only_the_differentiated_parameters_get_cotangents():
    """A gradient in one leaf alone equals that leaf of the full gradient."""
    full = jax.grad(lambda p: loss_stored(p, DRIVE, U0)[0])(PARAMS)

    def one(c):
        return loss_stored({**PARAMS, "c": c}, DRIVE, U0)[0]

    np.testing.assert_allclose(float(jax.grad(one)(PARAMS["c"])), float(full["c"]), rtol=1e-12)


def test_switching_time_derivative_matches_central_differences():
    """d loss / d lag through the edge: the cotangent carried by the step that ends on the
    edge, against central differences of tight solves (the forced response's jump at the
    switch makes this derivative large)."""
    def of_lag(lag, rtol):
        return loss_stored(PARAMS, {"lag": lag}, U0, rtol)[0]

    g = float(jax.grad(lambda lag: of_lag(lag, 1e-10))(DRIVE["lag"]))
    h = 1e-6
    lag = float(DRIVE["lag"])
    fd = (float(of_lag(jnp.asarray(lag + h), 1e-12)) - float(of_lag(jnp.asarray(lag - h), 1e-12))
          ) / (2 * h)
    assert abs(fd) > 1e-6
    np.testing.assert_allclose(g, fd, rtol=2e-4)


def test_reverse_mode_under_vmap():
    """Per-lane gradients under vmap equal the lanes' separate gradients."""
    cs = jnp.array([30.0, 40.0, 60.0])
    grad_c = jax.jit(jax.grad(lambda c: loss_stored({**PARAMS, "c": c}, DRIVE, U0)[0]))
    batched = jax.vmap(grad_c)(cs)
    for c, gb in zip(cs, batched):
        np.testing.assert_allclose(float(gb), float(grad_c(c)), rtol=1e-9)


def test_step_budget_exhausted_is_reported():
    small = stored_step_solve(field_t, field_seg, segment_arg, 8)
    _, _, result, _ = small(PARAMS, DRIVE, U0, TS, DRIVE["lag"][None], jnp.asarray(T1),
                            jnp.asarray(1e-8), jnp.asarray(1e-8))
    assert int(result) == int(diffrax.RESULTS.max_steps_reached._value)


L_STIFF = 2.0e3  # 1/s, the stiff mode's rate
T_STIFF = 0.25  # s


def _stiff_t(t, u, args):
    """x' = -x (slow, sets the state's steps); z' = -L (z - c), z from its equilibrium."""
    return jnp.stack([-u[0], -L_STIFF * (u[1] - args[0]["c"])])


def _stiff_seg(u, args, cmd):
    return _stiff_t(0.0, u, args)


def _stiff_grad(cap):
    solve = stored_step_solve(_stiff_t, _stiff_seg, lambda ts, a: ts[..., None], 4000,
                              stability_cap=cap)

    def z_end(c):
        u0 = jnp.stack([1.0, jax.lax.stop_gradient(c)])  # z at its equilibrium, tangent 0
        _, u_end, _, n = solve({"c": c}, {}, u0, jnp.zeros(1), jnp.array([0.5 * T_STIFF]),
                               jnp.asarray(T_STIFF), jnp.asarray(1e-6), jnp.asarray(1e-6))
        return u_end[1], n

    return jax.grad(z_end, has_aux=True)(jnp.asarray(0.5))


@pytest.mark.check  # two compilations of the stored-step solve and its backward pass
def test_stability_cap_keeps_the_adjoint_of_a_stiff_mode_at_rest_right():
    """dz(T)/dc = 1 - exp(-L T). The state's error estimate is zero for z, so the plain
    steps follow x alone, far past Tsit5's limit 3.3 / L, and the discrete adjoint over them
    explodes; with the stability cap (``stability_cap=True``) it is right."""
    exact = 1.0 - np.exp(-L_STIFF * T_STIFF)
    g_cap, n_cap = _stiff_grad(True)
    g_plain, n_plain = _stiff_grad(False)
    np.testing.assert_allclose(float(g_cap), exact, rtol=1e-5)
    assert not abs(float(g_plain) - exact) < 1e-2
    assert int(n_plain) < int(n_cap) < 2 * 3.3 ** -1 * L_STIFF * T_STIFF  # about L T / 3


@pytest.mark.slow  # the backward solve's compilation: 10-35 s
def test_backsolve_adjoint_has_the_layout_and_the_parameter_gradient_of_the_default():
    """``diffrax.BacksolveAdjoint`` (the continuous adjoint, integrated backward with its own
    error control) through ``diffrax_solve``: the same outputs (at ``ts`` and at ``t1``) and
    values, and parameter gradients within the tolerance of the discrete adjoint's."""
    bs = diffrax.BacksolveAdjoint()
    u0 = jnp.array([1e-3, 0.0])

    def loss(p, adjoint):
        sol = diffrax_solve(field_t, (p, DRIVE), u0, T1, TS, DRIVE["lag"][None], 1e-8, 1e-8,
                            MAX_STEPS, adjoint=adjoint)
        us, u_end = sol.ys
        assert us.shape == (TS.shape[0], 2) and u_end.shape[-1] == 2
        return jnp.sum(us[:, 0] ** 2) + u_end[-1, 1] ** 2

    np.testing.assert_allclose(float(jax.jit(lambda p: loss(p, bs))(PARAMS)),
                               float(jax.jit(lambda p: loss(p, None))(PARAMS)), rtol=1e-13)
    g_bs = jax.jit(jax.grad(lambda p: loss(p, bs)))(PARAMS)
    g_rca = jax.jit(jax.grad(lambda p: loss(p, None)))(PARAMS)
    for k in PARAMS:
        assert abs(float(g_rca[k])) > 0.0
        np.testing.assert_allclose(float(g_bs[k]), float(g_rca[k]), rtol=1e-5, err_msg=k)
    with pytest.raises(ValueError, match="every step"):
        diffrax_solve(field_t, (PARAMS, DRIVE), u0, T1, TS, DRIVE["lag"][None], 1e-8, 1e-8,
                      MAX_STEPS, adjoint=bs, steps=True)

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


def loss_diffrax(params, drive, u0, rtol=1e-8):
    sol = diffrax_solve(field_t, (params, drive), u0, T1, TS, drive["lag"][None], rtol, rtol,
                        MAX_STEPS)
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

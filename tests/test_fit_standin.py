"""The fit's logic on a cheap stand-in model (tests/helpers/fit.py): nuisance scattering,
Jacobian assembly against jax.jacfwd, the lag central difference, the LM driver's stopping
rules, and a noise-free stand-in fit that recovers its truth."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax import fitting
from epvajax.fitting import FitSettings
from epvajax.units import MM, PSI
from tests.helpers.fit import TRUE, standin_model, true_point, with_data_at

LAG_FD_STEP = 0.04  # fitting's lag central-difference step (optimiser units)

# compiled once per model shape (eager evaluation of the stand-in is op by op, slow)
_res = eqx.filter_jit(lambda m, u: m.residuals(u))
_jacfwd = eqx.filter_jit(lambda m, u: jax.jacfwd(m.residuals)(u))
_jac = eqx.filter_jit(lambda m, u: m.jacobian(u))
_full = eqx.filter_jit(lambda m, u: m.evaluate_jacobian(u))
_jvp = eqx.filter_jit(lambda m, u, t: jax.jvp(m.residuals, (u,), (t,))[1])
_jvp_ad = eqx.filter_jit(lambda m, u, t: jax.jvp(m.residuals_ad, (u,), (t,))[1])


@pytest.fixture(scope="module")
def problem():
    """The stand-in model (3 recordings, 7 cycles in 2 groups, every nuisance) with its
    data at a point whose nuisances are all nonzero."""
    m = standin_model()
    u = true_point(m)
    return with_data_at(m, u), u


def test_split_scatters_the_nuisances(problem):
    """``split`` places each entry of u: physical parameters through their bijectors,
    offsets (mm) and supply corrections (psi) at their recording, per-cycle values through
    their bijectors in cycle order."""
    m, u = problem
    params, off, dp, per_cycle = m.split(u)
    un = np.asarray(u)
    for i, n in enumerate(("cd_in", "c_f")):  # trainable leaves in PARAM_NAMES order
        want = getattr(m.props, n).bijector.forward(u[i])
        assert float(getattr(params, n)) == float(want)
    assert float(params.k_p) == float(TRUE.k_p)  # frozen
    for j, (kind, r) in enumerate(m.nuis_index):
        got = (off if kind == "offset" else dp)[r]
        assert float(got) == un[2 + j] * (MM if kind == "offset" else PSI)
    ng = m.n_global
    assert ng == 2 + 6
    for j, kind in enumerate(m.cycle_kinds):
        want = fitting.CYCLE_NUISANCE_BIJECTOR[kind].forward(u[ng + 7 * j: ng + 7 * (j + 1)])
        np.testing.assert_array_equal(np.asarray(per_cycle[kind]), np.asarray(want))


def test_residuals_are_zero_at_the_truth(problem):
    m, u = problem
    r = np.asarray(_res(m, u))
    assert r.shape == (5 * 60 + 2 * 100,)
    assert np.max(np.abs(r)) < 1e-12
    assert np.max(np.abs(np.asarray(_res(m, u + 0.01)))) > 1e-3


@pytest.mark.parametrize("route", ["jacobian", "evaluate_jacobian"])
def test_jacobian_equals_jacfwd_of_the_residuals(problem, route):
    """With forward-mode lag columns (``lag_fd=False``) both Jacobian routes (the traceable
    one and the LM driver's one program, solve tangents scattered back) equal jax.jacfwd of
    the residual function, column for column."""
    m, u = problem
    m = dataclasses.replace(m, lag_fd=False)
    assert not m.uses_lag_fd
    u = u + 0.05  # away from the truth: nonzero residuals
    want = np.asarray(_jacfwd(m, u))
    if route == "jacobian":
        got = np.asarray(_jac(m, u))
    else:
        r, got, blocks, results = _full(m, u)
        got = np.asarray(got)
        np.testing.assert_allclose(np.asarray(r), np.asarray(_res(m, u)), rtol=0,
                                   atol=1e-13)
        assert [np.asarray(x).tolist() for x in results] == [[0] * 5, [0] * 2]
        assert [b.shape for b in blocks] == [(5, 60), (2, 100)]
    assert got.shape == (500, 2 + 6 + 14)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))


def test_lag_columns_are_the_central_difference(problem):
    """Default route: the lag columns are ``(r(u + e) - r(u - e)) / (2 h)`` with ``e`` the
    lag step in every cycle at once, scattered into each cycle's rows; every other column
    is forward mode (jacfwd)."""
    m, u = problem
    u = u + 0.05
    jac = np.asarray(_full(m, u)[1])
    want = np.asarray(_jacfwd(m, u))
    ng, nc = m.n_global, m.n_cycles
    np.testing.assert_allclose(jac[:, : ng + nc], want[:, : ng + nc], rtol=1e-12,
                               atol=1e-12 * np.max(np.abs(want)))
    e = m.lag_fd_step(u)
    assert np.count_nonzero(np.asarray(e)) == nc and float(np.max(e)) == LAG_FD_STEP
    diff = (np.asarray(_res(m, u + e)) - np.asarray(_res(m, u - e))) / (2 * LAG_FD_STEP)
    rows = m.row_cycle()
    for c in range(nc):
        col = jac[:, ng + nc + c]
        np.testing.assert_allclose(col[rows == c], diff[rows == c], rtol=1e-9,
                                   atol=1e-9 * np.max(np.abs(diff)))
        assert np.all(col[rows != c] == 0.0)
    # a central difference of a smooth function: close to the exact derivative
    lag_fd = jac[:, ng + nc:]
    lag_ad = want[:, ng + nc:]
    assert np.linalg.norm(lag_fd - lag_ad) < 1e-2 * np.linalg.norm(lag_ad)


def test_per_cycle_columns_are_scattered_into_their_cycle(problem):
    """Each per-cycle column is nonzero only in its own cycle's rows, and the per-cycle
    columns of a kind sum to the forward-mode derivative along ones over all its cycles
    (the one tangent :meth:`ad_columns` takes per kind)."""
    m, u = problem
    u = u + 0.05
    jac = np.asarray(_jac(m, u))
    rows = m.row_cycle()
    assert rows.tolist() == sum(([c] * n for c, n in
                                 zip(range(7), [60] * 5 + [100] * 2)), [])
    ng, nc = m.n_global, m.n_cycles
    shift = jac[:, ng: ng + nc]
    for c in range(nc):
        assert np.all(shift[rows != c, c] == 0.0) and np.any(shift[rows == c, c] != 0.0)
    t = jnp.zeros_like(u).at[ng: ng + nc].set(1.0)
    along = np.asarray(_jvp(m, u, t))
    np.testing.assert_allclose(shift.sum(axis=1), along, rtol=1e-13, atol=1e-15)
    # the per-recording columns: the offset of recording r moves only its rows, by 1
    rec_of_row = np.concatenate([np.repeat(np.asarray(g.rec), g.n) for g in m.groups])
    mask = np.concatenate([np.asarray(g.mask).ravel() for g in m.groups])
    for j, (kind, r) in enumerate(m.nuis_index):
        col = jac[:, m.n_phys + j]
        assert np.all(col[rec_of_row != r] == 0.0)
        if kind == "offset":
            np.testing.assert_array_equal(col[rec_of_row == r], mask[rec_of_row == r] * 1.0)


def test_custom_jvp_is_the_jacobian(problem):
    """``residuals_ad``'s JAX derivative (what optimistix and optax see) is J @ t."""
    m, u = problem
    u = u + 0.05
    t = jnp.linspace(-1.0, 1.0, u.shape[0])
    got = _jvp_ad(m, u, t)
    np.testing.assert_allclose(np.asarray(got), np.asarray(_jac(m, u) @ t), rtol=1e-13,
                               atol=1e-15)


# ------------------------------------------------------------------ stopping rules


def test_accepted_step_rules_fire_exactly_at_their_tolerance():
    s = FitSettings()
    v = fitting.accepted_step_verdict
    assert v(0.02, 0.2, False, False, s.se_tol, s.gn_tol) is None
    assert v(s.se_tol, 0.2, False, False, s.se_tol, s.gn_tol) == "step below 0.01 standard errors"
    assert v(np.nextafter(s.se_tol, 1), 0.2, False, False, s.se_tol, s.gn_tol) is None
    assert v(0.02, s.gn_tol, False, False, s.se_tol, s.gn_tol) == \
        "Gauss-Newton optimum within 0.1 standard errors"
    assert v(0.02, np.nextafter(s.gn_tol, 1), False, False, s.se_tol, s.gn_tol) is None
    assert v(0.02, 0.2, True, False, s.se_tol, s.gn_tol) == "small step"
    assert v(0.02, 0.2, False, True, s.se_tol, s.gn_tol) == "small loss change"
    # precedence: the first rule that holds names the reason
    assert v(0.0, 0.0, True, True, s.se_tol, s.gn_tol).startswith("step below")


def test_small_step_and_small_loss_change_boundaries():
    u = jnp.array([2.0, -4.0])
    xtol = 1e-8
    edge = xtol * (4.0 + xtol)
    assert fitting.is_small_step(jnp.array([edge, 0.0]), u, xtol)
    assert not fitting.is_small_step(jnp.array([0.0, -np.nextafter(edge, 1)]), u,
                                               xtol)
    assert fitting.is_small_loss_change(2.0, 1.5, 0.25)  # fell by exactly ftol loss_old
    assert not fitting.is_small_loss_change(2.0, np.nextafter(1.5, 0), 0.25)
    assert fitting.is_small_loss_change(1.0, 1.5, 1e-10)  # a rise is no fall


def test_no_progress_rule():
    n = fitting.MAX_REJECTIONS
    assert not fitting.no_progress(1e-6, 1.0, n - 1)
    assert fitting.no_progress(1e-6, 1.0, n)
    assert fitting.no_progress(1e-7, 1.0, 1)
    assert not fitting.no_progress(np.nextafter(1e-7, 1), 1.0, 1)


def test_stall_conditions_and_verdicts():
    s = FitSettings()
    cond = fitting.stall_conditions
    assert cond(s.stall_gn_tol, 1.0, 10.0, 1.0, s.stall_gn_tol, s.settle_tol) == \
        (True, False, False)
    assert cond(1.0, 1e-6, 1.0, 1.0, s.stall_gn_tol, s.settle_tol) == (False, True, False)
    assert cond(1.0, 2e-6, 1.0, s.settle_tol, s.stall_gn_tol, s.settle_tol) == \
        (False, False, True)
    assert cond(1.0, 2e-6, 1.0, float("inf"), s.stall_gn_tol, s.settle_tol) == \
        (False, False, False)
    v = fitting.stall_verdict
    assert v(0.3, 1.0, True, False, False, False, 0.0) == \
        (True, "no further step accepted; Gauss-Newton optimum 0.3 standard errors away")
    assert v(0.3, 1.0, False, True, False, False, 0.0)[1].startswith("at the ODE solver's")
    assert v(0.96, 0.085, False, False, True, False, 0.0) == (True, (
        "settled: last step 0.085 standard errors, no further step accepted "
        "(Gauss-Newton estimate 0.96 standard errors)"))
    ok, reason = v(2.0, 1.0, False, False, False, True, 0.5)
    assert ok and "loss +0.5 there" in reason
    assert v(2.0, 1.0, False, False, False, False, 0.0) == \
        (False, "stalled 2 standard errors from the Gauss-Newton optimum")


# ------------------------------------------------------------------ the LM driver


@pytest.fixture(scope="module")
def fit_problem():
    """The stand-in with offsets and per-cycle nuisances (a supply correction would be
    confounded with cd_in in the stand-in's amplitude), data at a known truth."""
    m = standin_model(nuisance=("offset",))
    u = true_point(m)
    return with_data_at(m, u), u


def test_noise_free_standin_fit_recovers_the_truth(fit_problem):
    """LM from 10 % and 5 % off in the physical parameters and all nuisances zero:
    converged, the truth recovered to 1e-8 (every entry of u), the loss falling."""
    m, u_true = fit_problem
    u0 = jnp.zeros_like(u_true).at[:2].set(
        fitting.to_unconstrained(TRUE, m.props))  # the preset: 10 % and 5 % off
    history = []
    n_obs = int(sum(np.asarray(g.mask).sum() for g in m.groups))
    out = fitting.lm_drive(lambda v: _full(m, v), lambda v: _res(m, v), u0, FitSettings(),
                           n_obs, lambda it, loss, v, extra=None: history.append(float(loss)))
    assert out.converged, out.reason
    assert 3 <= out.iterations < 50
    np.testing.assert_allclose(np.asarray(out.u), np.asarray(u_true), rtol=1e-8, atol=1e-8)
    p = m.split(out.u)[0]
    for n in ("c_f", "cd_in"):
        assert float(getattr(p, n)) == pytest.approx(float(getattr(m.split(u_true)[0], n)),
                                                     rel=1e-8)
    assert history[0] > 1e6 * history[-1]


def test_lm_drive_stops_at_max_iter(fit_problem):
    """One iteration allowed: not converged, reason max_iter, one iteration."""
    m, u_true = fit_problem
    u0 = jnp.zeros_like(u_true).at[:2].set(fitting.to_unconstrained(TRUE, m.props))
    out = fitting.lm_drive(lambda v: _full(m, v), lambda v: _res(m, v), u0,
                           FitSettings(max_iter=1), 500, lambda *a: None)
    assert (out.converged, out.reason, out.iterations) == (False, "max_iter", 1)


def _linear(jac_sign):
    """r(u) = A u - b (exact minimiser ``u*``); the Jacobian handed to LM is ``jac_sign A``."""
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.normal(size=(30, 3)))
    u_star = jnp.array([0.3, -1.2, 2.0])
    b = a @ u_star + 0.01 * jnp.asarray(rng.normal(size=30))

    def res(u):
        return a @ u - b

    return (lambda u: (res(u), jac_sign * a)), res, u_star


def test_lm_drive_on_a_linear_problem_stops_at_the_gauss_newton_optimum():
    full, res, _ = _linear(1.0)
    u0 = jnp.zeros(3)
    out = fitting.lm_drive(full, res, u0, FitSettings(), 30, lambda *a: None)
    u_ls = np.linalg.lstsq(np.asarray(full(u0)[1]), -np.asarray(res(u0)), rcond=None)[0]
    assert out.converged and out.reason in (
        "step below 0.01 standard errors", "Gauss-Newton optimum within 0.1 standard errors")
    np.testing.assert_allclose(np.asarray(out.u), u_ls, rtol=1e-6)


def test_lm_drive_with_a_wrong_jacobian_is_refuted_at_its_start():
    """A Jacobian of the wrong sign: every damped step and the Gauss-Newton step raise the
    loss, so LM rejects until no progress is possible and the stall rule ends it "at the
    loss's resolution" at the start point, with only the start recorded."""
    full, res, _ = _linear(-1.0)
    u0 = jnp.zeros(3)
    history = []
    out = fitting.lm_drive(full, res, u0, FitSettings(), 30,
                           lambda it, loss, v, extra=None: history.append(it))
    assert out.converged, out.reason
    assert out.reason.startswith("at the loss's resolution: no damped step and not the "
                                 "Gauss-Newton optimum")
    assert history == [0] and 1 <= out.iterations <= fitting.MAX_REJECTIONS
    np.testing.assert_array_equal(np.asarray(out.u), np.asarray(u0))

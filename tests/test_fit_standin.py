"""The fit's logic on a cheap stand-in model (tests/helpers/fit.py): nuisance scattering,
Jacobian assembly against jax.jacfwd, the lag central difference, the LM driver's stopping
rules, a noise-free stand-in fit that recovers its truth, fit bounds, result files that
restore the fitted model, and the optax optimisers' convergence reports."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax
from epvajax import EpvaError, OperatingPoint, fitting
from epvajax.bench import Recording, load_params_file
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
    """One iteration allowed: not converged, the reason saying it stopped at max_iter
    before a convergence test held, one iteration."""
    m, u_true = fit_problem
    u0 = jnp.zeros_like(u_true).at[:2].set(fitting.to_unconstrained(TRUE, m.props))
    out = fitting.lm_drive(lambda v: _full(m, v), lambda v: _res(m, v), u0,
                           FitSettings(max_iter=1), 500, lambda *a: None)
    assert (out.converged, out.iterations) == (False, 1)
    assert out.reason == ("max_iter: Levenberg-Marquardt stopped after 1 iterations before "
                          "its convergence test held")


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


# ------------------------------------------------- bounds, result files, convergence honesty

BOUNDED_FREE = ("c_f", "cd_in", "alpha_p")
#: in optimiser order (PARAM_NAMES order)
BOUNDED_ORDER = tuple(n for n in epvajax.PARAM_NAMES if n in BOUNDED_FREE)


def _zero_recording():
    """A 2-cycle recording (12 ms period, 2e-4 s samples) with zero lift: only its shape
    and operating point enter :func:`fitting.build_problem`."""
    op = OperatingPoint(80.0, 12.0, 0.25, 2.4, oil_psi=90.0)
    t = np.arange(120) * 2e-4
    z = np.zeros_like(t)
    return Recording(t=t, lift=z, sol1_cmd=z, sol2_cmd=z, cycle=np.repeat(np.arange(2), 60),
                     op=op, source="standin.csv")


def _bounded_standin(props, target):
    """A linear stand-in of the fit (30 residuals, as ``_linear``: one compile of the LM
    steps for the module): ``A (x(u) - x_target) / x_scale`` with ``x(u)`` the three
    physical values ``from_unconstrained`` gives through the properties' bijectors."""
    a = jnp.asarray(np.random.default_rng(7).normal(size=(30, 3)))
    scale = jnp.asarray([float(getattr(TRUE, n)) for n in BOUNDED_ORDER])
    x_t = jnp.asarray([target[n] for n in BOUNDED_ORDER])

    def res(u):
        p = fitting.from_unconstrained(u, TRUE, props)
        return a @ ((jnp.stack([getattr(p, n) for n in BOUNDED_ORDER]) - x_t) / scale)

    return jax.jit(lambda u: (res(u), jax.jacfwd(res)(u))), jax.jit(res)


@pytest.fixture(scope="module")
def bounded_fit():
    """LM on the stand-in with the props :func:`fitting.build_problem` makes for bounds
    ``cd_in`` (0.5, 0.72), ``alpha_p`` (0.8, 0.95), the data wanting cd_in 0.77."""
    s = FitSettings(free=BOUNDED_FREE, nuisance=(), cycle_nuisance=(),
                    bounds={"cd_in": (0.5, 0.72), "alpha_p": (0.8, 0.95)})
    props = fitting.build_problem([_zero_recording()], TRUE, s).props
    full, res = _bounded_standin(props, dict(c_f=80.0, cd_in=0.77, alpha_p=0.9))
    u0 = fitting.to_unconstrained(TRUE, props)
    out = fitting.lm_drive(full, res, u0, s, 30, lambda *a, **k: None)
    return s, props, out, fitting.from_unconstrained(out.u, TRUE, props)


def test_bounds_are_the_bijectors_and_the_fit_stays_inside(bounded_fit):
    """Each bound is its parameter's bijector (an Interval; the others keep theirs); the
    fitted values stay inside, cd_in pressed against its upper bound (the data want
    0.77), alpha_p inside (0.8, 0.95) though nothing pushes it out."""
    _, props, out, fitted = bounded_fit
    assert props.cd_in.bijector == fitting.Interval(0.5, 0.72)
    assert props.alpha_p.bijector == fitting.Interval(0.8, 0.95)
    assert props.c_f.bijector == fitting.Log()
    assert 0.719 < float(fitted.cd_in) <= 0.72
    assert 0.8 < float(fitted.alpha_p) < 0.95
    assert np.isfinite(np.asarray(out.u)).all()


def test_bounds_rejected_with_one_line():
    """A start value outside its bounds, bounds outside the range (with a relation: alpha_p
    >= 1/gas_k), on a frozen or unknown parameter, or not an interval: one line each."""
    cases = [
        ({"cd_in": (0.5, 0.69)}, r"^fit bounds of cd_in: start value 0.7 is outside "
                                 r"\(0.5, 0.69\)$"),
        ({"c_f": (10.0, 20.0)}, r"^fit bounds of c_f: start value 75.2 N s/m is outside "
                                r"\(10, 20\)$"),
        ({"cd_in": (0.3, 1.2)}, r"^fit bounds of cd_in: \(0.3, 1.2\) is not inside its range "
                                r"\(0, 1\]$"),
        ({"alpha_p": (0.6, 0.95)}, r"^fit bounds of alpha_p: \(0.6, 0.95\) is not inside its "
                                   r"range \[0.714286, 1\]$"),
        ({"k_p": (1e3, 1e5)}, r"^fit bounds: 'k_p' is not a free parameter"),
        ({"c_x": (1.0, 2.0)}, r"^fit bounds: unknown parameter 'c_x'$"),
        ({"c_f": (200.0, 10.0)}, r"^fit bounds of c_f: low 200 must be below high 10$"),
        ({"c_f": (10.0,)}, r"^fit bounds of c_f: expected \(low, high\)"),
    ]
    for bounds, pattern in cases:
        s = FitSettings(free=BOUNDED_FREE, bounds=bounds)
        with pytest.raises(EpvaError, match=pattern):
            fitting.fit([_zero_recording()], TRUE, s)
    b = fitting.bounds_bijectors({"c_f": (10.0, np.inf)}, ("c_f",), TRUE)["c_f"]
    assert b == fitting.Log(10.0)
    assert float(b.forward(b.inverse(jnp.asarray(75.2)))) == pytest.approx(75.2, rel=1e-14)


def test_fit_refuses_start_and_frozen_values_outside_their_ranges():
    """The start values and the frozen base are checked before anything else."""
    bad = eqx.tree_at(lambda p: p.c_f, TRUE, jnp.asarray(-3.0))
    with pytest.raises(EpvaError, match=r"^fit start values: c_f = -3 N s/m is outside its "
                                        r"range \(0, inf\)$"):
        fitting.fit([_zero_recording()], bad, FitSettings())
    frozen = eqx.tree_at(lambda p: p.k_p, TRUE, jnp.asarray(0.0))
    with pytest.raises(EpvaError, match=r"^fit start values: k_p = 0 N/m is outside"):
        fitting.fit([_zero_recording()], frozen, FitSettings())


def _result_of(settings, fitted) -> fitting.FitResult:
    """A :class:`fitting.FitResult` around the fitted stand-in parameters (the statistics
    left empty: the file's model is what is tested)."""
    est = {n: fitting.ParamEstimate(float(getattr(fitted, n)), 0.0, (0.0, 0.0))
           for n in BOUNDED_ORDER}
    return fitting.FitResult(
        parameters=est, nuisance={}, cycle_nuisance={}, correlation=np.eye(3),
        names=list(BOUNDED_ORDER), converged=True, reason="stand-in", iterations=1,
        history=[], residual_stats={"rmse_mm": 0.0}, warnings=[], condition_number=1.0,
        wall_time_s=0.0, compile_time_s=0.0, settings=dataclasses.asdict(settings),
        selections=[], params=fitted)


def test_result_file_restores_the_fitted_model_bitwise(bounded_fit, tmp_path):
    """``to_json`` records every parameter of the fitted model and the settings (free set,
    bounds, nuisances); ``load_params_file`` restores every leaf bit for bit, whatever the
    base; a result file without ``model_parameters`` gives the fitted values on the base."""
    s, _, _, fitted = bounded_fit
    res = _result_of(s, fitted)
    path = tmp_path / "fit.json"
    res.write_json(path)
    doc = json.loads(path.read_text())
    assert list(doc["model_parameters"]) == list(epvajax.PARAM_NAMES)
    assert doc["settings"]["free"] == list(BOUNDED_FREE)
    assert doc["settings"]["bounds"] == {"cd_in": [0.5, 0.72], "alpha_p": [0.8, 0.95]}
    assert doc["settings"]["nuisance"] == [] and doc["settings"]["cycle_nuisance"] == []
    chapter2 = epvajax.default_params("chapter2")
    back = load_params_file(path, chapter2)
    for n in epvajax.PARAM_NAMES:
        a, b = np.asarray(getattr(back, n)), np.asarray(getattr(fitted, n))
        assert a.dtype == b.dtype == np.float64 and a.tobytes() == b.tobytes(), n
    assert float(back.k_p) == float(TRUE.k_p) != float(chapter2.k_p)  # bench, not the base
    del doc["model_parameters"]  # a result file written without them
    path.write_text(json.dumps(doc))
    old = load_params_file(path, chapter2)
    assert float(old.cd_in) == float(fitted.cd_in) and float(old.k_p) == float(chapter2.k_p)


class _Quadratic(eqx.Module):
    """The smallest model the optax driver takes: residuals ``u - 1``."""

    def residuals_ad(self, u):
        return u - 1.0


@pytest.mark.parametrize("method, max_iter, lr, reason", [
    ("adam", 3, 0.02, "max_iter: adam stopped after 3 iterations; it has no convergence test "
                      "of its own"),
    ("sgd", 40, 0.0, "sgd has no convergence test: stopped after 10 iterations with the loss "
                     "settled (within 1e-6 of its best for 10 iterations), not a tested optimum"),
])
def test_optax_runs_never_report_converged(method, max_iter, lr, reason):
    """Adam and SGD have no stopping rule of their own: at max_iter, or with a settled loss
    (learning rate 0: the loss never moves), the run is not converged and says why."""
    s = FitSettings(method=method, max_iter=max_iter, learning_rate=lr)
    out = fitting.drive_problem(fitting.FitProblem(_Quadratic(), jnp.zeros(3), None, (), []),
                                s, None, lambda *a, **k: None)
    assert (out.converged, out.reason) == (False, reason)


@pytest.mark.slow
def test_standin_fit_at_its_bound_through_the_fit_pipeline(tmp_path):
    """build_problem -> drive_problem -> summarize on the stand-in lift, cd_in bounded to
    (0.5, 0.72) while the data were made at 0.77: the fitted cd_in is pressed against the
    bound with a warning and no standard error, c_f keeps a finite one, and the result file
    restores the fitted model bit for bit."""
    from epvajax.fitting import evaluate_full
    from epvajax.fitting._summary import summarize
    from tests.helpers.fit import FREE, standin_lift

    s = FitSettings(free=FREE, nuisance=(), cycle_nuisance=(), bounds={"cd_in": (0.5, 0.72)},
                    max_iter=12)
    problem = fitting.build_problem([_zero_recording()], TRUE, s)
    model = dataclasses.replace(problem.model, lift_fn=standin_lift)
    free = dataclasses.replace(model, props=fitting.default_properties(FREE))
    truth = epvajax.replace_params(TRUE, c_f=float(TRUE.c_f) * 1.1, cd_in=0.77)
    u_true = fitting.to_unconstrained(truth, free.props)
    data = with_data_at(free, u_true)
    problem = problem._replace(model=dataclasses.replace(model, groups=data.groups))

    def full_fn(v):
        return evaluate_full(problem.model, v)

    drive = fitting.drive_problem(problem, s, full_fn, lambda *a, **k: None)
    res = summarize(problem, drive, full_fn, s, [], 0.0, evaluate_full)
    assert 0.72 - 1e-6 * 0.22 <= res.parameters["cd_in"].value <= 0.72
    assert any(w.startswith("cd_in = 0.72 is at its bound 0.72") for w in res.warnings)
    assert np.isnan(res.parameters["cd_in"].stderr)
    assert 0 < res.parameters["c_f"].stderr < np.inf
    res.write_json(tmp_path / "fit.json")
    back = load_params_file(tmp_path / "fit.json", epvajax.default_params())
    for n in epvajax.PARAM_NAMES:
        assert np.asarray(getattr(back, n)).tobytes() == \
            np.asarray(getattr(res.params, n)).tobytes(), n


def test_below_resolution_rule():
    """The loss missed its prediction by at least the model's whole promised gain, the
    model's optimum within the tolerance: stop; a smaller miss, a farther optimum or a
    non-finite loss: go on. The promised gain is s^2 d^2 / 2."""
    rule = fitting.below_resolution
    # loss 1.0, predicted gain 1e-4, trial at 1.0 + 5e-5: missed by 1.5e-4
    assert rule(0.9, 1.5e-4 * (1 - 1e-9), 1.0, 1.0 + 5e-5, 1e-4, 1.0)
    assert not rule(0.9, 1.5e-4 * (1 + 1e-9), 1.0, 1.0 + 5e-5, 1e-4, 1.0)
    assert not rule(np.nextafter(1.0, 2), 1e-6, 1.0, 1.0 + 5e-5, 1e-4, 1.0)
    assert not rule(0.9, 1e-6, 1.0, float("nan"), 1e-4, 1.0)
    assert rule(0.0, 0.0, 1.0, 1.0, 0.0, 0.0)  # d 0 <= tol 0, promised 0 <= miss 0
    jac = jnp.asarray(np.random.default_rng(1).normal(size=(40, 2)))
    r = jnp.asarray(np.random.default_rng(2).normal(size=40))
    d, gain = fitting.promised_gain(jac, r, 40)
    s2 = float(r @ r) / 38
    assert d == pytest.approx(fitting.gauss_newton_distance(jac, r, 40)[0], rel=1e-12)
    assert gain == pytest.approx(0.5 * s2 * d * d, rel=1e-12)


def test_lm_drive_stops_where_the_loss_cannot_resolve_the_model():
    """A linear problem whose residuals carry a jagged term (amplitude 1e-3, frequency
    1e7 in sum(u): noise in u at the scale of the last steps) that its Jacobian does not
    see, as the ODE solve's step sequence is to the bench fit: the rule ends the fit at the
    first rejection (3 iterations against 7 with it off), within 0.2 standard errors of
    the smooth part's least-squares optimum."""
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.normal(size=(30, 3)))
    b = a @ jnp.array([0.3, -1.2, 2.0]) + 0.01 * jnp.asarray(rng.normal(size=30))
    v = jnp.asarray(rng.normal(size=30))

    def res(u):
        return a @ u - b + 1e-3 * jnp.sin(1e7 * jnp.sum(u)) * v

    u_ls = np.linalg.lstsq(np.asarray(a), np.asarray(b), rcond=None)[0]
    outs = [fitting.lm_drive(lambda u: (res(u), a), res, jnp.zeros(3),
                             FitSettings(resolution_gn_tol=tol), 30, lambda *x, **k: None)
            for tol in (1.0, 0.0)]
    on, off = outs
    assert on.converged and on.reason.startswith(
        "at the loss's resolution: the Gauss-Newton optimum 0.35 standard errors away")
    assert (on.iterations, off.iterations) == (3, 7)
    r = np.asarray(a @ on.u - b)
    du = np.asarray(on.u) - u_ls
    assert np.sqrt(du @ np.asarray(a.T @ a) @ du / (r @ r / 27)) < 0.2


def test_start_probe_checks_the_columns_that_reach_the_solve(problem):
    """The start probe takes one residual evaluation per direction that reaches the ODE
    solve (physical parameters, supply corrections) and none for the offsets and shifts,
    whose columns are exact derivatives of the post-processing: a wrong physical column
    stops the fit naming it; an offset column is not looked at."""
    from fitting._probe import check_start_jacobian

    m, u = problem
    u = u + 0.05
    r, jac = _full(m, u)[:2]
    jac = np.asarray(jac)
    names = [f"g{i}" for i in range(m.n_global)]
    calls = []

    def res_fn(v):
        calls.append(v)
        return _res(m, v)

    def with_col(col, factor):
        bad = jac.copy()
        bad[:, col] *= factor
        return lambda v: (r, bad)

    solve_idx = m._solve_tangents()
    off = next(m.n_phys + j for j, (kind, _) in enumerate(m.nuis_index) if kind == "offset")
    assert off not in solve_idx
    check_start_jacobian(m, u, with_col(off, 1e3), res_fn, names, "test")
    assert len(calls) == len(solve_idx) < len(m._ad_tangents(u))
    with pytest.raises(EpvaError, match="column for g0 is .*x off"):
        check_start_jacobian(m, u, with_col(0, 1e3), res_fn, names, "test")

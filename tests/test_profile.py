"""Profile-likelihood intervals (epvajax.fitting.profile_problem / profile_intervals) on a
nonlinear two-parameter model whose profile is known by brute force: y = A exp(-k t) with
noise (the profile over k in closed form, A being linear), and the ``--intervals`` option of
``epvajax fit``."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from epvajax.fitting import CHI2_95, FitSettings, profile_problem
from scipy.optimize import brentq, minimize_scalar

import epvajax  # noqa: F401 (float64)
from epvajax import EpvaError, fitting
from epvajax.cli import _fit as cli_fit

T = np.linspace(0.0, 3.0, 16)
Y = 1.0 * np.exp(-1.5 * T) + 0.08 * np.random.default_rng(3).standard_normal(T.size)
N_OBS = T.size


def _ssr_k(k):
    """The residual sum of squares minimised over A (linear) at rate k: the closed form."""
    e = np.exp(-k * T)
    a = (Y @ e) / (e @ e)
    return float(np.sum((a * e - Y) ** 2))


def _ssr_a(a):
    """... minimised over k (one-dimensional, bounded search) at amplitude a."""
    return float(minimize_scalar(lambda k: np.sum((a * np.exp(-k * T) - Y) ** 2),
                                 bounds=(0.01, 20.0), method="bounded",
                                 options=dict(xatol=1e-12)).fun)


def _problem(bij_k):
    """``(full_fn, res_fn, u_hat, entries, s2)`` of the model in optimiser units: A real,
    k through ``bij_k``."""
    bij_a = fitting.Affine()

    def res(u):
        return bij_a.forward(u[0]) * jnp.exp(-bij_k.forward(u[1]) * T) - Y

    res_j = jax.jit(res)
    full = jax.jit(lambda u: (res(u), jax.jacfwd(res)(u)))
    k = minimize_scalar(_ssr_k, bounds=(0.1, 10.0), method="bounded",
                        options=dict(xatol=1e-13)).x
    e = np.exp(-k * T)
    u = jnp.asarray([(Y @ e) / (e @ e), float(bij_k.inverse(k))])  # the optimum
    r = np.asarray(res_j(u))
    s2 = float(r @ r) / (N_OBS - 2)
    return full, res_j, u, {"A": (0, bij_a), "k": (1, bij_k)}, s2


def _brute_ends(ssr, hat, s2, lo, hi):
    """The two crossings of (ssr(x) - ssr(hat)) / s2 = CHI2_95 inside (lo, hi)."""
    base = ssr(hat)

    def f(x):
        return (ssr(x) - base) / s2 - CHI2_95

    return brentq(f, lo, hat, xtol=1e-12), brentq(f, hat, hi, xtol=1e-12)


@pytest.fixture(scope="module")
def log_k():
    full, res, u, entries, s2 = _problem(fitting.Log())
    prof = profile_problem(full, res, u, entries, s2, FitSettings(), N_OBS)
    return full, u, entries, s2, prof


def test_profile_interval_of_k_equals_the_brute_force_profile(log_k):
    """Through a Log bijector (searched in log k), the ends match the closed-form profile
    over k within 0.01 standard errors, and they are not the Gauss-Newton ends (the model is
    nonlinear in k: the interval is asymmetric)."""
    full, u, entries, s2, prof = log_k
    k_hat = math.exp(float(u[1]))
    j = np.asarray(full(u)[1]) * np.array([1.0, 1.0 / k_hat])  # columns in k's units
    se_k = math.sqrt(s2 * np.linalg.inv(j.T @ j)[1, 1])
    want = _brute_ends(_ssr_k, k_hat, s2, 0.05, 10.0)
    got = prof["k"].interval
    assert got[0] < k_hat < got[1]
    np.testing.assert_allclose(got, want, atol=0.01 * se_k)
    gn = (k_hat - 1.96 * se_k, k_hat + 1.96 * se_k)
    assert max(abs(got[0] - gn[0]), abs(got[1] - gn[1])) > 0.05 * se_k
    assert prof["k"].at_bound == (False, False)
    assert all(abs(q - CHI2_95) <= 0.01 for q in prof["k"].q)


def test_profile_interval_of_a_refits_the_nonlinear_parameter(log_k):
    """The profile over A re-fits k (nonlinear) at every trial: ends as a brute-force
    profile with k minimised numerically."""
    _, u, _, s2, prof = log_k
    a_hat = float(u[0])
    want = _brute_ends(_ssr_a, a_hat, s2, 0.3, 3.0)
    np.testing.assert_allclose(prof["A"].interval, want, rtol=0, atol=2e-4)


def test_profile_interval_ends_at_a_bound():
    """With k bounded above by 2.2 (an Interval bijector) inside the unbounded profile
    interval, the upper end is the bound, marked; the lower end is unchanged."""
    full, res, u, entries, s2 = _problem(fitting.Interval(0.1, 2.2))
    k_hat = float(entries["k"][1].forward(u[1]))
    free_lo, free_hi = _brute_ends(_ssr_k, k_hat, s2, 0.05, 10.0)
    assert free_hi > 2.2 > k_hat
    prof = profile_problem(full, res, u, entries, s2, FitSettings(), N_OBS, names=["k"])
    assert set(prof) == {"k"}
    assert prof["k"].interval[1] == 2.2 and prof["k"].at_bound == (False, True)
    assert abs(prof["k"].interval[0] - free_lo) < 2e-3


def test_profile_problem_refuses_an_unknown_name(log_k):
    full, u, entries, s2, _ = log_k
    with pytest.raises(EpvaError, match="'c_x' is not a fitted parameter"):
        profile_problem(full, full, u, entries, s2, FitSettings(), N_OBS, names=["c_x"])


def test_cli_intervals_option_parses_without_fitting():
    """``--intervals`` is gauss-newton by default, takes profile, refuses anything else
    (argparse: exit 2), and reaches the settings."""
    import argparse

    ap = argparse.ArgumentParser()
    cli_fit.add_parser(ap.add_subparsers())
    args = ap.parse_args(["fit", "x.csv"])
    assert args.intervals == "gauss-newton"
    args = ap.parse_args(["fit", "x.csv", "--intervals", "profile"])
    assert cli_fit._settings(args, [{}]).intervals == "profile"
    with pytest.raises(SystemExit) as e:
        ap.parse_args(["fit", "--intervals", "likelihood"])
    assert e.value.code == 2


def test_fit_settings_refuse_an_unknown_interval_kind():
    with pytest.raises(EpvaError, match="unknown intervals 'bayes'"):
        fitting.build_problem([], None, FitSettings(intervals="bayes"))


def test_profile_intervals_in_the_json_and_the_text_summary():
    """A result with a profile interval: the JSON keeps the Gauss-Newton ``ci95`` and adds
    ``profile95`` with its bound flags; the text summary shows both, the bound marked; a
    profile equal to the Gauss-Newton interval is said to be the same."""
    est = {"c_f": fitting.ParamEstimate(80.0, 1.0, (78.04, 81.96)),
           "cd_in": fitting.ParamEstimate(0.7, 0.01, (0.6804, 0.7196))}
    res = fitting.FitResult(
        parameters=est, nuisance={}, cycle_nuisance={}, correlation=np.eye(2),
        names=list(est), converged=True, reason="test", iterations=1, history=[],
        residual_stats={"rmse_mm": 0.01}, warnings=[], condition_number=1.0,
        wall_time_s=0.0, compile_time_s=0.0, settings={}, selections=[],
        params=epvajax.default_params("bench"),
        profile={"c_f": fitting.ProfileInterval((78.5, 83.0), (False, True), (3.84, 1.2), 7),
                 "cd_in": fitting.ProfileInterval((0.6804, 0.7196), (False, False),
                                                  (3.84, 3.84), 6)})
    doc = res.to_json()
    assert doc["intervals"] == "profile"
    assert doc["parameters"]["c_f"]["ci95"] == [78.04, 81.96]
    assert doc["parameters"]["c_f"]["profile95"] == [78.5, 83.0]
    assert doc["parameters"]["c_f"]["profile_at_bound"] == [False, True]
    lines = cli_fit.interval_table(res)
    assert "profile likelihood" in lines[0]
    c_f = next(x for x in lines if x.startswith("c_f"))
    assert "[78.04, 81.96]; profile [78.5, 83 (bound)]" in c_f
    assert next(x for x in lines if x.startswith("cd_in")).endswith("; profile the same")
    res.profile = None
    assert res.to_json()["intervals"] == "gauss-newton"
    assert "profile" not in cli_fit.interval_table(res)[1]

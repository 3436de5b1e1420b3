"""Coverage of the fit's 95 % intervals over many noise draws, on the cheap stand-in lift
(tests/helpers/fit.py) through the fit's own pipeline (build_problem -> drive_problem ->
summarize, then profile_intervals): the Gauss-Newton intervals of the physical parameters
and the sensor offset hold the truth about 95 % of the time and the standardised errors
have unit spread, and the profile intervals agree. The full-size version on the level-one
model is experiments/fitting_checks/coverage.py (docs/RESULTS.md)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from epvajax.fitting import FitSettings, evaluate_full
from epvajax.fitting._summary import summarize

import epvajax
from epvajax import OperatingPoint, fitting
from epvajax.bench import Recording
from epvajax.units import MM
from tests.helpers.fit import FREE, TRUE, standin_lift, with_data_at

DRAWS = 60
NOISE = 0.01 * MM  # white sensor noise of the draws, m
OFFSET = 0.02 * MM  # true sensor offset, m


def _zero_recording():
    """A 2-cycle recording (12 ms period, 2e-4 s samples) with zero lift: only its shape and
    operating point enter :func:`fitting.build_problem`."""
    op = OperatingPoint(80.0, 12.0, 0.25, 2.4, oil_psi=90.0)
    t = np.arange(120) * 2e-4
    z = np.zeros_like(t)
    return Recording(t=t, lift=z, sol1_cmd=z, sol2_cmd=z, cycle=np.repeat(np.arange(2), 60),
                     op=op, source="standin.csv")


def _truth_problem(settings):
    """The stand-in problem with noise-free data at a known truth (physical parameters off
    the preset, an offset, per-cycle shifts and lags), and that truth."""
    problem = fitting.build_problem([_zero_recording()], TRUE, settings)
    model = dataclasses.replace(problem.model, lift_fn=standin_lift)
    truth = epvajax.replace_params(TRUE, c_f=float(TRUE.c_f) * 1.1,
                                   cd_in=float(TRUE.cd_in) * 0.95)
    u_true = jnp.concatenate([fitting.to_unconstrained(truth, model.props),
                              jnp.asarray([OFFSET / MM, 0.3, -0.2, 0.4, -0.5])])
    model = with_data_at(model, u_true)
    want = {n: float(getattr(truth, n)) for n in problem.phys_names}
    want["nuisance.standin.offset"] = OFFSET
    return problem._replace(model=model), want


def _fit_draw(problem, settings, seed):
    """Fit one noise draw through the fit's pipeline; returns the FitResult."""
    rng = np.random.default_rng(seed)
    g = problem.model.groups[0]
    noisy = dataclasses.replace(g, meas=g.meas + NOISE * rng.standard_normal(g.meas.shape))
    p = problem._replace(model=dataclasses.replace(problem.model, groups=(noisy,)))

    def full_fn(v):
        return evaluate_full(p.model, v)

    drive = fitting.drive_problem(p, settings, full_fn, lambda *a, **k: None)
    return summarize(p, drive, full_fn, settings, [], 0.0, evaluate_full)


@pytest.mark.slow
def test_gauss_newton_and_profile_intervals_cover_the_truth():
    """Over 60 draws (180 intervals) the Gauss-Newton intervals hold the truth 163-178 times
    (the central 99 % of Binomial(180, 0.95)); the standardised errors have mean within
    0.3 and spread 0.8-1.2 (wrong standard errors by 25 % fail it); on the first 6 draws the
    profile intervals (:func:`fitting.profile_intervals`) lie within 0.1 standard errors
    of the Gauss-Newton ones (the stand-in is nearly linear at this noise) at q = 3.84."""
    s = FitSettings(free=FREE, nuisance=("offset",), cycle_nuisance=("shift", "lag"))
    problem, want = _truth_problem(s)
    z, covered = [], 0
    for seed in range(DRAWS):
        res = _fit_draw(problem, s, seed)
        assert res.converged, res.reason
        est = dict(res.parameters, **res.nuisance)
        for n, true in want.items():
            e = est[n]
            z.append((e.value - true) / e.stderr)
            covered += e.ci95[0] <= true <= e.ci95[1]
        if seed < 6:
            prof = fitting.profile_intervals(res)
            assert set(prof) == set(res.parameters)
            for n, p in prof.items():
                e = res.parameters[n]
                assert np.allclose(p.interval, e.ci95, rtol=0, atol=0.1 * e.stderr), n
                assert p.at_bound == (False, False)
                assert np.allclose(p.q, fitting.CHI2_95, atol=0.01)
    z = np.asarray(z)
    assert 163 <= covered <= 178, covered
    assert abs(np.mean(z)) < 0.3 and 0.8 < np.std(z) < 1.2, (np.mean(z), np.std(z))

"""Fitting on synthetic data with known truth: all bench imperfections with the nuisances
fitted, a joint fit over operating points, and the optax and optimistix methods end to end.
All ODE-heavy: the noise-free recovery is ``slow`` (``make test``); the fits with every
imperfection, the joint fit and the optax/optimistix runs take minutes each and are in the
``check`` tier (``make checks``, with the interval coverage over 30 noise seeds of
benchmarks/fit_checks.py)."""

import dataclasses

import numpy as np
import pytest

import epvajax
from epvajax import fitting
from epvajax import OperatingPoint
from epvajax.bench import synthesize
from epvajax.units import MM, MS, PSI
from epvajax.fitting import FitSettings

OP = OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0)  # the 5000 rpm bench point
TRUE = epvajax.replace_params(  # as the shipped data: the bench preset moved off
    epvajax.default_params("bench"),
    **{k: float(getattr(epvajax.default_params("bench"), k)) * f
       for k, f in {"c_f": 1.10, "cd_in": 0.95, "cd_out": 1.05, "alpha_p": 0.97}.items()},
)
START = epvajax.default_params("bench")


def _z(res, names):
    return {n: (res.parameters[n].value - float(getattr(TRUE, n))) / res.parameters[n].stderr
            for n in names}


@pytest.fixture(scope="module")
def clean_rec():
    rec, _ = synthesize(TRUE, OP, 1)
    return rec


@pytest.fixture(scope="module")
def all_imperfections_fit():
    """Noise, quantisation, offset, supply ripple and solenoid jitter, 3 cycles; offset and
    per-cycle shift and lag fitted, from the preset (3-10 % off the truth)."""
    rec, _ = synthesize(TRUE, OP, 3, noise=0.015 * MM, resolution=0.005 * MM,
                        offset=0.040 * MM, ripple=0.3 * PSI, jitter=0.05 * MS, seed=11)
    return fitting.fit([rec], START, FitSettings(max_cycles=3))


@pytest.mark.check
def test_all_imperfections_with_nuisances_fitted(all_imperfections_fit):
    """Residuals at the noise level, the physical parameters within 3 standard errors of
    the truth (the 99.7 % intervals; four 95 % intervals all hold only 81 % of the time),
    and the offset recovered."""
    res = all_imperfections_fit
    assert res.converged, res.reason
    assert 0.013 < res.rmse_mm < 0.017  # noise 15 um (+ 1.4 um quantisation)
    assert abs(res.residual_stats["lag1_autocorrelation"]) < 0.1  # no structure left
    for n, z in _z(res, fitting.DEFAULT_FREE).items():
        assert abs(z) < 3.0, (n, z, res.parameters[n])
    off = res.nuisance["nuisance.<synthetic>.offset"]
    assert abs(off.value - 0.040 * MM) < 3 * off.stderr + 1e-7


@pytest.mark.check
def test_all_imperfections_shifts_follow_the_jitter(all_imperfections_fit):
    """The fitted shifts equal the synthetic solenoid-1 jitter (same generator, same draws)
    within 3 of their own standard errors.

    With the warm-up to the periodic state (``fitting.WARMUP_PERIODS``) they are 6.3-7.4 us
    late at 1.7-2.0 of their standard errors (3.7 us). They lie on one side: the shifts are
    strongly correlated with the physical parameters (cd_in here +1.6 standard errors), so
    one noise draw moves them together; without noise they are recovered to 0.3 us (the
    test below)."""
    res = all_imperfections_fit
    rng = np.random.default_rng(11)
    rng.standard_normal(3)  # ripple
    j1 = 0.05 * MS * rng.standard_normal(3)
    shifts = np.asarray(res.cycle_nuisance["shift"]["values"])
    se = np.asarray(res.cycle_nuisance["shift"]["stderr"])
    assert np.all(np.abs(shifts - j1) < 3.0 * se), (shifts, j1, se)


@pytest.mark.slow
def test_all_imperfections_noise_free_recovers_the_truth():
    """Offset, supply ripple and solenoid jitter without sensor noise or quantisation, 3
    chained cycles (as the shipped data are made): the fit recovers the four physical
    parameters to 7e-4 and the per-cycle shifts to 0.3 us, i.e. the fitted model is the
    generator's to the generator's own accuracy. The data are made by ``simulate_cycle``
    at rtol 1e-6, and that solve's error limits the recovery: fitted at rtol 1e-9 (an
    accurate model) cd_in comes out 5.0e-4 low and the shifts 0.19-0.25 us early; the fit
    at its default tolerance gives 4.6e-4 and 0.16-0.21 us. With every cycle started after
    a single warm-up period instead of ``WARMUP_PERIODS`` cd_out comes out 1.0e-3 high,
    alpha_p 6e-4 and a shift 0.31 us off."""
    rec, _ = synthesize(TRUE, OP, 3, offset=0.040 * MM, ripple=0.3 * PSI, jitter=0.05 * MS,
                        seed=11)
    res = fitting.fit([rec], START, FitSettings(max_cycles=3))
    assert res.converged, res.reason
    for n in fitting.DEFAULT_FREE:
        assert res.parameters[n].value == pytest.approx(float(getattr(TRUE, n)), rel=7e-4), n
    rng = np.random.default_rng(11)
    rng.standard_normal(3)  # ripple
    j1 = 0.05 * MS * rng.standard_normal(3)
    shifts = np.asarray(res.cycle_nuisance["shift"]["values"])
    assert np.all(np.abs(shifts - j1) < 0.3e-6), (shifts, j1)


@pytest.mark.check
def test_joint_fit_over_operating_points():
    """The two bench points (24 and 100 ms at 80 psi), one cycle each with 15 um noise,
    fitted jointly: converged, the parameters within 3 standard errors of the truth, each
    recording's residual at the noise level, and the joint intervals narrower than those
    of the 24 ms point alone.

    The frozen parameters are at their true values (``alpha_p`` is not fitted here): from
    ``START``, whose ``alpha_p`` is 3 % off the truth, the fit makes up for the
    mis-specified frozen parameter with c_f 11.6 standard errors low (loss 0.72 mm^2 at
    the truth against 0.35 at that optimum: the data do not come from the model being
    fitted)."""
    op2 = OperatingPoint(80.0, 100.0, 0.25, 5.0, oil_psi=90.0)
    r1, _ = synthesize(TRUE, OP, 1, noise=0.015 * MM, seed=21)
    r2, _ = synthesize(TRUE, op2, 1, noise=0.015 * MM, seed=22)
    r1 = dataclasses.replace(r1, source="p5000.csv")
    r2 = dataclasses.replace(r2, source="p1200.csv")
    names = ("c_f", "cd_in", "cd_out")
    settings = FitSettings(free=names, nuisance=(), cycle_nuisance=(), max_cycles=1)
    start = epvajax.replace_params(TRUE, **{n: float(getattr(START, n)) for n in names})
    res = fitting.fit([r1, r2], start, settings)
    assert res.converged, res.reason
    for n, z in _z(res, names).items():
        assert abs(z) < 3.0, (n, z, res.parameters[n])
    per = res.residual_stats["per_recording"]
    assert set(per) == {"p5000", "p1200"}
    assert all(0.013 < v["rmse_mm"] < 0.017 for v in per.values())
    assert per["p1200"]["op"]["period_ms"] == 100.0
    alone = fitting.fit([r1], start, settings)
    for n in names:
        assert res.parameters[n].stderr < alone.parameters[n].stderr, n


@pytest.mark.check
def test_optimistix_and_adam_end_to_end(clean_rec):
    """The selectable optimisers reach the same optimum as LM on noise-free data (one free
    parameter, start 5 % off): optimistix's LM to 0.5 %, optax's Adam to 1 %."""
    start = epvajax.replace_params(TRUE, c_f=float(TRUE.c_f) * 1.05)
    base = dict(free=("c_f",), nuisance=(), cycle_nuisance=(), max_cycles=1)
    res = fitting.fit([clean_rec], start, FitSettings(method="optimistix", **base))
    assert res.converged, res.reason
    assert res.parameters["c_f"].value == pytest.approx(float(TRUE.c_f), rel=5e-3)
    assert res.rmse_mm < 2e-3
    res = fitting.fit([clean_rec], start,
                      FitSettings(method="adam", learning_rate=0.01, max_iter=60, **base))
    assert res.parameters["c_f"].value == pytest.approx(float(TRUE.c_f), rel=1e-2)
    assert res.history[-1]["loss"] < 0.05 * res.history[0]["loss"]

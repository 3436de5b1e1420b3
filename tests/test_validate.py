"""Validation of a fit on held-out recordings (``fitting.validate``, ``epvajax validate``).

The statistics on synthetic traces against hand-computed values; the model path
(nuisance re-estimation, the verdict) on the analytic stand-in lift of tests/helpers/fit.py;
the CLI's bad input in-process; one slow end-to-end run on the shipped recordings.
"""

import json
import os

import numpy as np
import pytest
from matplotlib.figure import Figure

import epvajax
from epvajax import OperatingPoint, fitting
from epvajax.bench import Recording
from epvajax.cli import main
from epvajax.units import MM, MS
from tests.helpers.fit import TRUE, W, standin_lift

SIGMA = 15e-6  # m, the noise of the synthetic data


# ------------------------------------------------------------------ synthetic traces


def _trapezoid(t_ms):
    """Lift (mm): 0 until 1 ms, up to 10 mm at 3 ms, held, down to 0 from 6 to 8 ms."""
    return np.interp(t_ms, [0.0, 1.0, 3.0, 6.0, 8.0, 10.0], [0.0, 0.0, 10.0, 10.0, 0.0, 0.0])


def _trace(measured_mm, simulated_mm, dt_ms=0.01, cycle=0):
    t = np.arange(measured_mm.size) * dt_ms * MS
    return fitting.CycleTrace("rec", cycle, t, measured_mm * MM, simulated_mm * MM)


T_MS = np.arange(1000) * 0.01  # one 10 ms cycle at 10 us


def test_timing_and_peak_errors_hand_computed():
    """Simulated = 0.9 x measured delayed by 0.2 ms: the 1 mm level (10 % of the measured
    10 mm peak) is crossed at 1.2 / 7.8 ms measured and 1.4222 / 7.9778 ms simulated;
    simulated = measured + 0.02 mm crosses 4 us early and late."""
    meas = _trapezoid(T_MS)
    e = fitting._residuals.cycle_errors(_trace(meas, 0.9 * _trapezoid(T_MS - 0.2)))
    assert e["peak_error_mm"] == pytest.approx(-1.0, abs=1e-12)
    assert e["opening_error_ms"] == pytest.approx(0.2 + 1.0 / 4.5 - 0.2, abs=1e-9)
    assert e["closing_error_ms"] == pytest.approx(0.2 - 1.0 / 45.0, abs=1e-9)
    assert fitting.crossing_times(T_MS, meas, 1.0) == pytest.approx((1.2, 7.8), abs=1e-12)
    e = fitting._residuals.cycle_errors(_trace(meas, meas + 0.02))
    assert e["rmse_mm"] == pytest.approx(0.02, rel=1e-12)
    assert e["peak_error_mm"] == pytest.approx(0.02, abs=1e-12)
    assert e["opening_error_ms"] == pytest.approx(-0.004, abs=1e-9)
    assert e["closing_error_ms"] == pytest.approx(0.004, abs=1e-9)
    # a simulated valve that never opens has no timing: NaN, counted as undefined
    st = fitting.validation_statistics([_trace(meas, 0.0 * meas), _trace(meas, meas + 0.02)])
    assert st.timing_undefined == 1
    assert st.opening_error_ms == pytest.approx(-0.004, abs=1e-9)  # the defined cycle only
    assert st.peak_error_mm == pytest.approx((-10.0 + 0.02) / 2, abs=1e-12)
    assert st.peak_error_max_mm == pytest.approx(10.0, abs=1e-12)


def test_statistics_rmse_and_variance_tests_by_hand():
    """RMSE, mean, max, the chi-square test (T, nu, two-sided p) and the F test by hand,
    for white residuals with P nuisances taken."""
    v = fitting._tails

    rng = np.random.default_rng(3)
    meas = _trapezoid(T_MS)
    res = [0.015 * rng.standard_normal(T_MS.size) for _ in range(4)]
    traces = [_trace(meas, meas + r, cycle=k) for k, r in enumerate(res)]
    st = fitting.validation_statistics(traces, SIGMA, n_nuisance=9)
    r = np.concatenate(res)
    assert st.n_samples == r.size == 4000 and st.n_cycles == 4 and st.n_nuisance == 9
    assert st.rmse_mm == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-12)
    assert st.mean_mm == pytest.approx(np.mean(r), rel=1e-12)
    assert st.max_abs_mm == pytest.approx(np.max(np.abs(r)), rel=1e-12)
    rho1 = st.lag1_autocorrelation
    neff = 4000 * (1 - rho1**2) / (1 + rho1**2)
    nu = (4000 - 9) * neff / 4000
    t = nu * np.sum(r**2) / (4000 - 9) / 0.015**2
    assert st.effective_samples == pytest.approx(neff, rel=1e-12)
    assert st.test == "chi-square" and st.dof == pytest.approx(nu, rel=1e-12)
    assert st.statistic == pytest.approx(t, rel=1e-12)
    assert st.p_value == pytest.approx(2 * min(v.chi2_tails(t, nu)), rel=1e-9)
    assert st.rmse_ratio == pytest.approx(np.sqrt(np.sum(r**2) / (4000 - 9)) / 0.015)
    assert st.consistent is True and st.verdict == "consistent"
    st = fitting.validation_statistics(traces, SIGMA, n_nuisance=9, noise_dof=3000.0)
    x = t / nu
    assert st.test == "F" and st.statistic == pytest.approx(x, rel=1e-12)
    assert st.p_value == pytest.approx(2 * min(v.f_tails(x, nu, 3000.0)), rel=1e-9)
    # the same residuals 20 % larger than the stated noise: rejected; no sigma: no test
    traces = [_trace(meas, meas + 1.2 * x, cycle=k) for k, x in enumerate(res)]
    st = fitting.validation_statistics(traces, SIGMA, 9)
    assert st.consistent is False and st.verdict == "above the noise"
    assert fitting.validation_statistics(traces).consistent is None
    # residuals much smaller than the noise estimate are inconsistent too (two-sided)
    traces = [_trace(meas, meas + 0.5 * x, cycle=k) for k, x in enumerate(res)]
    assert fitting.validation_statistics(traces, SIGMA).verdict == "below the noise"


def _ar1(rng, phi, n, draws=None):
    """AR(1) series of unit marginal variance (``draws`` of them along a first axis)."""
    shape = (n,) if draws is None else (n, draws)
    e = rng.standard_normal(shape) * np.sqrt(1 - phi**2)
    x = np.empty(shape)
    x[0] = rng.standard_normal(shape[1:])
    for i in range(1, n):
        x[i] = phi * x[i - 1] + e[i]
    return x if draws is None else x.T


def test_autocorrelation_of_white_and_ar1_residuals():
    """White residuals: rho_1 ~ 0, Ljung-Box not significant, decorrelated at lag 1.
    AR(1) with phi = 0.8: rho_k ~ 0.8^k, first below 1/e at lag 5 (0.8^4 = 0.41,
    0.8^5 = 0.33), Ljung-Box significant, effective samples n (1 - 0.64) / (1 + 0.64)."""
    rng = np.random.default_rng(5)
    n, meas = T_MS.size, _trapezoid(T_MS)
    white = [rng.standard_normal(n) * 0.015 for _ in range(20)]
    st = fitting.validation_statistics([_trace(meas, meas + w) for w in white], SIGMA)
    assert abs(st.lag1_autocorrelation) < 4 / np.sqrt(20 * n)
    assert st.ljung_box_p > 0.01 and st.ljung_box_lags == 20
    assert st.decorrelation_lag_samples == 1 and st.decorrelation_lag_ms == pytest.approx(0.01)
    ar = [_ar1(rng, 0.8, n) * 0.015 for _ in range(20)]
    st = fitting.validation_statistics([_trace(meas, meas + a) for a in ar], SIGMA)
    rho = fitting.residual_autocorrelation(ar, 6)
    np.testing.assert_allclose(rho, 0.8 ** np.arange(7), atol=0.03)
    assert st.lag1_autocorrelation == pytest.approx(rho[1], rel=1e-12)
    assert st.decorrelation_lag_samples == 5
    assert st.ljung_box_p < 1e-12
    assert st.effective_samples == pytest.approx(20 * n * 0.36 / 1.64, rel=0.05)


def test_effective_samples_keep_the_test_at_its_level_for_ar1_residuals():
    """AR(1) residuals (phi = 0.8) of exactly the stated variance: with the effective
    sample count the test rejects about 5 % of 300 draws; counting every sample as
    independent (rho_1 = 0 in the test) it rejects far more (~36 %)."""
    rng = np.random.default_rng(7)
    n, rejected, naive = 2000, 0, 0
    for x in _ar1(rng, 0.8, n, draws=300):
        rho1 = fitting.residual_autocorrelation([x], 1)[1]
        ssr = float(np.sum(x**2))
        rejected += not fitting.consistency_test(ssr, n, 0, rho1, 1.0)["consistent"]
        naive += not fitting.consistency_test(ssr, n, 0, 0.0, 1.0)["consistent"]
    assert 0.01 <= rejected / 300 <= 0.10
    assert naive / 300 > 0.2


#: SciPy's chi-square tails (x, dof, cdf, sf) at its quantiles 1e-6, 0.5, 1 - 1e-6
#: (scipy.stats.chi2; written out so that the fast tests need no SciPy import)
CHI2 = (
    (1.5707963267957187e-12, 1.0, 1e-06, 0.999999),
    (0.454936423119572, 1.0, 0.4999999999999997, 0.5000000000000002),
    (23.92812697687947, 1.0, 0.999999, 1.0000000000287557e-06),
    (0.0009782931625576812, 3.5, 9.999999999999997e-07, 0.999999),
    (32.051284971090325, 3.5, 0.999999, 1.0000000000287567e-06),
    (2.553637575728816, 20.0, 1.000000000000001e-06, 0.999999),
    (65.42068103496963, 20.0, 0.999999, 1.0000000000287544e-06),
    (801.6244376068657, 1000.0, 1.0000000000000031e-06, 0.9999990000000001),
    (999.333412403381, 1000.0, 0.5000000000000001, 0.49999999999999994),
    (1227.152421187278, 1000.0, 0.999999, 1.0000000000287542e-06),
    (97888.58221843735, 100000.0, 9.999999999999525e-07, 0.999999),
    (102140.21100646198, 100000.0, 0.999999, 1.0000000000288167e-06),
    (993292.0337421375, 1000000.0, 9.99999999999895e-07, 0.999999),
    (1006736.7596362823, 1000000.0, 0.999999, 1.000000000028623e-06),
)
#: SciPy's F tails (x, dof1, dof2, cdf, sf) at its quantiles 1e-4, 0.5, 1 - 1e-4
F_TAILS = (
    (1.7348914106683814e-08, 1.0, 5.0, 0.00010000000000000003, 0.9999),
    (124.94120241521364, 1.0, 5.0, 0.9999000000000001, 9.9999999999989e-05),
    (0.1170449779190487, 30.0, 4.0, 9.999999999999984e-05, 0.9999),
    (1.1649081896860236, 30.0, 4.0, 0.5, 0.5),
    (0.8634805864075368, 1793.0, 4991.0, 0.00010000000000000163, 0.9999),
    (1.1537405905584732, 1793.0, 4991.0, 0.9999, 9.999999999999036e-05),
    (0.8902520574587495, 100000.0, 2000.0, 0.00010000000000074477, 0.9998999999999992),
    (1.1291042773068731, 100000.0, 2000.0, 0.9999, 9.999999999996826e-05),
    (0.9895361345548614, 500000.0, 500000.0, 9.999999999995847e-05, 0.9999),
    (1.0105745157551478, 500000.0, 500000.0, 0.9998999999999999, 0.00010000000000004553),
)


def test_chi_square_and_f_tails_against_scipy():
    """The package's own tail areas (the package has no SciPy) against SciPy's, each to
    1e-6 of the smaller tail, from 1 to 10^6 degrees of freedom."""
    t = fitting._tails
    for x, k, lo, up in CHI2:
        got = t.chi2_tails(x, k)
        assert max(abs(got[0] - lo), abs(got[1] - up)) < 1e-6 * min(lo, up), (x, k, got)
    for x, d1, d2, lo, up in F_TAILS:
        got = t.f_tails(x, d1, d2)
        assert max(abs(got[0] - lo), abs(got[1] - up)) < 1e-5 * min(lo, up), (x, d1, d2, got)


# ------------------------------------------------------------------ the model path


def _standin_np(t, supply, on_time, lag):
    """tests/helpers/fit.py's stand-in lift (m) at TRUE, in NumPy."""
    amp = 1e-8 * float(TRUE.cd_in) * supply
    return amp * (1 - np.exp(-10 * float(TRUE.c_f) * t)) / (1 + np.exp(-(on_time + lag - t) / W))


def _recording(noise=SIGMA, offset=0.0, shifts=(20e-6, -30e-6, 10e-6, 0.0), seed=0,
               supply_psi=80.0, name="held_out"):
    """A stand-in recording: 4 cycles of 10 ms at 10 kHz, each delayed by its shift, plus
    a sensor offset and white noise."""
    op = OperatingPoint(supply_psi=supply_psi, period_ms=10.0, duty=0.25, lag_ms=2.0)
    d, n, dt = op.drive(), 100, 1e-4
    rng = np.random.default_rng(seed)
    tc = np.arange(n) * dt
    y = _standin_np(tc, float(d.supply), float(d.on_time), float(d.lag))
    lift = np.concatenate([np.interp(tc - sh, tc, y) + offset + noise * rng.standard_normal(n)
                           for sh in shifts])
    t = np.arange(lift.size) * dt
    cycle = np.arange(lift.size) // n
    cmd = ((t % 0.01) < 0.0025).astype(float)
    return Recording(t=t, lift=lift, sol1_cmd=cmd, sol2_cmd=cmd, cycle=cycle, op=op,
                     source=f"{name}.csv")


def _validate(recs, nuisance=("offset",), cycle=("shift", "lag"), sigma=SIGMA, params=TRUE):
    return fitting.validate(recs, params, fitting.FitSettings(nuisance=nuisance,
                                                              cycle_nuisance=cycle),
                            noise_sigma=sigma, lift_fn=standin_lift)


def _pair(noise=SIGMA, seed=1):
    """Two stand-in recordings (a: offset +0.04 mm at 80 psi, b: -0.02 mm at 70 psi) of
    one shape, so that every validation of a pair reuses one compiled program."""
    return [_recording(noise=noise, offset=0.04e-3, seed=seed, name="a"),
            _recording(noise=noise, offset=-0.02e-3, seed=seed + 1, supply_psi=70.0,
                       name="b", shifts=(-15e-6, 25e-6, 0.0, 5e-6))]


@pytest.fixture(scope="module")
def two_recordings():
    return _pair()


@pytest.fixture(scope="module")
def report(two_recordings):
    return _validate(two_recordings)


def test_validate_reestimates_the_nuisances_and_is_consistent(report):
    """Offsets and per-cycle shifts come back (the model is the data's), the residuals are
    the noise (RMSE within 15 % of 15 um), the verdict is consistent, and the degrees of
    freedom count the re-estimated nuisances (1 offset + 2 x 4 per-cycle per recording)."""
    nu = report.nuisance["per_recording"]
    assert nu["a"]["offset_mm"] == pytest.approx(0.04, abs=0.004)
    assert nu["b"]["offset_mm"] == pytest.approx(-0.02, abs=0.004)
    shifts = [c["shift_ms"] for c in report.cycles]
    np.testing.assert_allclose(shifts, np.array([20, -30, 10, 0, -15, 25, 0, 5]) * 1e-3,
                               atol=6e-3)
    assert report.estimate["converged"]
    assert report.rmse_mm == pytest.approx(0.015, rel=0.15)
    assert report.consistent is True
    assert [st.n_nuisance for st in report.recordings.values()] == [9, 9]
    assert report.overall.n_nuisance == 18 and report.overall.n_samples == 800
    assert all(abs(c["opening_error_ms"]) < 0.02 for c in report.cycles)


def test_verdict_flips_without_nuisances_with_inflated_noise_or_wrong_parameters(
        two_recordings):
    """Without the offsets and shifts the residuals carry them (inconsistent); data twice
    as noisy as the stated sigma are inconsistent; so is a c_f 10 % off."""
    none = _validate(two_recordings, nuisance=(), cycle=())
    assert none.estimate is None and none.overall.n_nuisance == 0
    assert none.rmse_mm > 0.03 and none.consistent is False
    assert none.recordings["a"].mean_mm == pytest.approx(-0.04, abs=0.01)
    noisy = _validate(_pair(noise=2 * SIGMA, seed=3))
    assert noisy.consistent is False and noisy.overall.verdict == "above the noise"
    assert noisy.overall.rmse_ratio == pytest.approx(2.0, rel=0.1)
    assert noisy.recordings["a"].consistent is False
    off = epvajax.replace_params(TRUE, c_f=float(TRUE.c_f) * 1.1)
    bad = _validate(two_recordings, params=off)
    assert bad.consistent is False and bad.rmse_mm > 2 * 0.015


def test_report_json_csv_and_figure(report, tmp_path):
    """to_json is plain JSON with the per-recording statistics and cycles; the CSV has
    one row per sample with residual = simulated - measured; the figure draws two axes
    per recording into the given Figure."""
    doc = json.loads(json.dumps(report.to_json()))
    assert doc["consistent"] is True and set(doc["recordings"]) == {"a", "b"}
    assert doc["overall"]["rmse_mm"] == pytest.approx(report.rmse_mm)
    assert len(doc["recordings"]["a"]["cycles"]) == 4 and "test" in doc["definitions"]
    path = tmp_path / "res.csv"
    report.write_residuals_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == "recording,cycle,time_s,measured_mm,simulated_mm,residual_mm"
    assert len(lines) == 1 + 800
    rows = np.array([[float(x) for x in ln.split(",")[2:]] for ln in lines[1:]])
    np.testing.assert_allclose(rows[:, 3], rows[:, 2] - rows[:, 1], atol=2e-6)
    assert lines[101].startswith("a,1,0.01,")  # cycle 1 of a starts at 10 ms
    fig = Figure()
    assert fitting.validation_figure(report, fig=fig) is fig
    assert len(fig.axes) == 4


# ------------------------------------------------------------------ the CLI


@pytest.fixture()
def fit_file(tmp_path):
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({
        "preset": "bench", "parameters": {"c_f": {"value": 80.0}},
        "settings": {"nuisance": ["offset"], "cycle_nuisance": ["shift", "lag"]},
        "residuals": {"sigma_mm": 0.015},
    }))
    return str(path)


def _bad_cases(tmp_path, fit_file):
    rec = str(tmp_path / "rec.csv.gz")  # never read: every case fails first
    bad_settings = tmp_path / "bad_settings.json"
    bad_settings.write_text(json.dumps({"parameters": {"c_f": {"value": 80.0}},
                                        "settings": {"nuisance": "offset"}}))
    return {
        "missing params": (["validate", rec, "--params", str(tmp_path / "nope.json")],
                           "nope.json: no such file"),
        "unknown nuisance": (["validate", rec, "--params", fit_file, "--nuisance", "drift"],
                             "--nuisance: unknown kind 'drift'"),
        "max cycles": (["validate", rec, "--params", fit_file, "--max-cycles", "0"],
                       "--max-cycles"),
        "max cycles text": (["validate", rec, "--params", fit_file, "--max-cycles", "few"],
                            "--max-cycles"),
        "sigma": (["validate", rec, "--params", fit_file, "--sigma-mm", "-1"], "--sigma-mm"),
        "settings": (["validate", rec, "--params", str(bad_settings)],
                     "settings.nuisance must be a list"),
        "out dir": (["validate", rec, "--params", fit_file, "--out",
                     str(tmp_path / "no_dir" / "r.csv")], "does not exist"),
        "plot dir": (["validate", rec, "--params", fit_file, "--plot",
                      str(tmp_path / "no_dir" / "f.png")], "does not exist"),
        "out is a dir": (["validate", rec, "--params", fit_file, "--out", str(tmp_path)],
                         "is a directory"),
        "missing recording": (["validate", rec, "--params", fit_file, "--json",
                               "--out", str(tmp_path / "r.csv")], "rec.csv.gz"),
    }


def test_cli_bad_input_one_line_exit_2_nothing_written(tmp_path, fit_file, capsys):
    """Every bad input exits 2 with one line naming what is wrong, before any simulation,
    and writes nothing."""
    cases = _bad_cases(tmp_path, fit_file)
    before = sorted(os.listdir(tmp_path))
    for name, (argv, needle) in cases.items():
        rc = main(argv)
        out, err = capsys.readouterr()
        assert rc == 2, name
        assert out == "", name
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("epvajax: error: "), (name, err)
        assert needle in lines[0], (name, lines[0])
        assert sorted(os.listdir(tmp_path)) == before, name


def test_cli_requires_params(capsys):
    with pytest.raises(SystemExit) as e:
        main(["validate", "x.csv"])
    assert e.value.code == 2
    assert "--params" in capsys.readouterr().err


def test_cli_reads_the_fit_files_noise_settings_and_sources(tmp_path):
    """From the fit file: the noise estimate with its dof reduced by its lag-1
    autocorrelation (F test), ``--sigma-mm`` taken as exact (chi-square); ``--nuisance fit``
    the fit's kinds; a warning for a file the fit itself used."""
    import argparse

    from epvajax.cli import _validate as cli

    rec = tmp_path / "seen.csv"
    rec.write_text("")
    doc = {"residuals": {"sigma_mm": 0.015, "dof": 4000, "lag1_autocorrelation": 0.5},
           "data": [{"source": str(rec), "cycles_used": [0, 99]}],
           "settings": {"nuisance": ["offset", "supply"], "cycle_nuisance": ["lag"]}}
    sigma, dof = cli._noise(argparse.Namespace(sigma_mm=None), doc, "fit.json")
    assert sigma == pytest.approx(15e-6) and dof == pytest.approx(4000 * 0.75 / 1.25)
    assert cli._noise(argparse.Namespace(sigma_mm=0.02), doc, "fit.json") == (2e-5, None)
    fit = cli._fit_settings(doc, "fit.json")
    assert cli._nuisance("fit", fit) == (("offset", "supply"), ("lag",))
    assert cli._nuisance("lag, offset", fit) == (("offset",), ("lag",))
    warn = cli._not_held_out([str(rec), str(tmp_path / "other.csv")], doc)
    assert len(warn) == 1 and "not held out" in warn[0] and "[0, 99]" in warn[0]


# ------------------------------------------------------------------ end to end (slow)


@pytest.mark.check
def test_cli_fit_1200_validate_5000_end_to_end(tmp_path, capsys):
    """Fit the shipped 1200 rpm recording cheaply (2 cycles), validate on the held-out
    5000 rpm one through the CLI with --plot, --out and --json: the held-out RMSE is within
    a factor 1.15 of the fit's noise estimate (both ~15 um: the data's noise), the
    re-estimated offset is the data's 0.040 mm, the timing errors are a few us, and the CSV
    and figure are written."""
    fit = tmp_path / "fit.json"
    rc = main(["fit", str(epvajax.shipped_data("bench_1200rpm_80psi.csv.gz")),
               "--max-cycles", "2", "--out", str(fit), "--quiet", "--no-compile-cache"])
    capsys.readouterr()
    assert rc == 0
    sigma = json.loads(fit.read_text())["residuals"]["sigma_mm"]
    out, png = tmp_path / "res.csv", tmp_path / "overlay.png"
    held_out = str(epvajax.shipped_data("bench_5000rpm_80psi.csv.gz"))
    rc = main(["validate", held_out, "--params", str(fit), "--max-cycles", "3", "--json",
               "--out", str(out), "--plot", str(png), "--quiet", "--no-compile-cache"])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    doc = json.loads(stdout)
    ov = doc["overall"]
    assert doc["noise_sigma_mm"] == pytest.approx(sigma)
    assert np.isfinite(ov["rmse_mm"]) and 1 / 1.15 < ov["rmse_mm"] / sigma < 1.15
    assert ov["n_cycles"] == 3 and ov["n_nuisance"] == 1 + 2 * 3
    assert doc["consistent"] in (True, False) and 0.0 <= ov["p_value"] <= 1.0
    rec = doc["recordings"]["bench_5000rpm_80psi"]
    assert doc["nuisance"]["per_recording"]["bench_5000rpm_80psi"]["offset_mm"] == \
        pytest.approx(0.040, abs=0.003)
    assert abs(rec["opening_error_ms"]) < 0.02 and abs(rec["closing_error_ms"]) < 0.05
    assert abs(rec["peak_error_mm"]) < 0.05
    lines = out.read_text().splitlines()
    assert len(lines) == 1 + ov["n_samples"]
    assert lines[1].startswith("bench_5000rpm_80psi,")
    assert png.stat().st_size > 10_000

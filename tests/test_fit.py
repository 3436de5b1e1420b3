"""Fitting: building blocks, noise-free recovery, CLI (the Jacobian against central differences
at rtol 1e-11 is in benchmarks/fit_checks.py)."""

import json
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax
from epvajax import EpvaError, OperatingPoint, fitting
from epvajax.bench import read_bench_csv, synthesize
from epvajax.fitting import (
    FitModel,
    FitSettings,
    build_groups,
    default_properties,
    from_unconstrained,
    select_cycles,
    to_unconstrained,
)
from epvajax.fitting._problem import huber
from epvajax.lsq import lm_init, lm_propose, lm_update

OP = OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0)  # the 5000 rpm bench point
TRUE = epvajax.default_params("bench")


def _off(p, **factors):
    return epvajax.replace_params(p, **{k: float(getattr(p, k)) * f for k, f in factors.items()})


@pytest.fixture(scope="module")
def clean_rec():
    rec, _ = synthesize(TRUE, OP, 1)
    return rec


def test_bijectors_round_trip_and_ranges():
    cases = [(fitting.Log(), 79.0), (fitting.Interval(0.05, 1.0), 0.7),
             (fitting.Affine(1e-3), -2e-5)]
    for b, x in cases:
        u = b.inverse(jnp.asarray(x))
        assert float(b.forward(u)) == pytest.approx(x, rel=1e-12)
    assert not fitting.Interval(0.05, 1.0).contains(1.2)
    assert not fitting.Log().contains(-1.0)
    props = default_properties(("c_f", "cd_in", "alpha_p"))
    u = to_unconstrained(TRUE, props)
    assert u.shape == (3,)
    back = from_unconstrained(u, TRUE, props)
    assert float(back.cd_in) == pytest.approx(float(TRUE.cd_in), rel=1e-12)
    with pytest.raises(EpvaError, match="outside its range"):
        to_unconstrained(epvajax.replace_params(TRUE, cd_in=1.5), props)
    with pytest.raises(EpvaError, match="unknown parameter 'c_x'"):
        default_properties(("c_x",))


def test_frozen_leaves_get_no_gradient():
    props = default_properties(("c_f",))
    u = to_unconstrained(TRUE, props)
    g = jax.grad(lambda p: from_unconstrained(u, p, props).k_p * 2.0)(TRUE)
    assert float(g.k_p) == 0.0  # frozen: stop_gradient


def test_huber_is_c1_and_quadratic_inside():
    r = jnp.linspace(-3, 3, 601)
    h = huber(r, 1.0)
    np.testing.assert_allclose(h[jnp.abs(r) <= 1], r[jnp.abs(r) <= 1])
    rho = 0.5 * h**2
    expect = jnp.where(jnp.abs(r) <= 1, 0.5 * r**2, jnp.abs(r) - 0.5)
    np.testing.assert_allclose(rho, expect, atol=1e-12)
    d = jax.vmap(jax.grad(lambda x: 0.5 * huber(x, 1.0) ** 2))(r)
    assert np.all(np.isfinite(d)) and float(jnp.max(jnp.abs(d))) <= 1.0 + 1e-12


def test_lm_matches_closed_form_on_exponential_decay():
    """LM on y = a exp(-b t) + noise agrees with scipy's least_squares to 1e-8."""
    from scipy.optimize import least_squares

    t = np.linspace(0, 4, 50)
    rng = np.random.default_rng(0)
    y = 2.0 * np.exp(-1.3 * t) + 0.01 * rng.standard_normal(50)
    f = jax.jit(lambda u: u[0] * jnp.exp(-u[1] * t) - y)
    jf = jax.jit(jax.jacfwd(f))
    u = jnp.array([1.0, 0.5])
    st = lm_init(u, f(u), jf(u))
    for _ in range(40):
        step, pred = lm_propose(st)
        st, rho = lm_update(st, step, pred, f(st.u + step), st.jac)
        if rho > 1e-4:
            st = st._replace(jac=jf(st.u))
    ref = least_squares(lambda v: np.asarray(f(jnp.asarray(v))), [1.0, 0.5], xtol=1e-14, ftol=1e-14)
    np.testing.assert_allclose(np.asarray(st.u), ref.x, rtol=1e-8)


@pytest.mark.slow
def test_noise_free_recovery_within_half_percent(clean_rec):
    start = _off(TRUE, c_f=1.10, cd_in=0.93)
    res = fitting.fit([clean_rec], start, FitSettings(free=("c_f", "cd_in"), cycle_nuisance=()))
    assert res.converged, res.reason
    for n in ("c_f", "cd_in"):
        assert res.parameters[n].value == pytest.approx(float(getattr(TRUE, n)), rel=5e-3)
    assert res.rmse_mm < 1e-3  # < 1 um: the model reproduces its own data
    assert res.history[0]["loss"] > 100 * res.history[-1]["loss"]
    # the first evaluation's time (its compilation) is measured before the start probe
    assert 0.0 < res.compile_time_s < res.history[0]["time_s"]
    doc = res.to_json()
    assert set(doc["parameters"]["c_f"]) == {"value", "stderr", "ci95"}
    json.dumps(doc)  # serialisable, no NaN objects


def test_warm_up_periods_per_cycle(clean_rec):
    """Cycle k of a recording is warmed up over min(k + lead_periods, WARMUP_PERIODS)
    periods from rest; a lead that is not a whole number >= 0 is one EpvaError."""
    sel = select_cycles(clean_rec, None, "r")
    for lead, want in ((0, 0), (1, 1), (2, 2), (10, fitting.WARMUP_PERIODS)):
        (g,) = build_groups([sel], lead)
        assert np.asarray(g.warm_periods).tolist() == [want] and g.n_warm == want
    for bad in (-1, 1.5, True):
        with pytest.raises(EpvaError, match="lead_periods"):
            build_groups([sel], bad)
    with pytest.raises(EpvaError, match="lead_periods"):
        fitting.fit([clean_rec], None, FitSettings(lead_periods=-1))


@pytest.mark.slow
def test_recordings_of_different_periods_share_one_solve():
    """A 24 ms and a 100 ms recording at one sample period are one group (one batched
    solve, the shorter lanes masked past their period), and each recording's residuals are
    those of the recording fitted alone to 0.5 um, with a nonzero shift so that the held
    end of the shorter cycle is exercised. The lanes are independent solves but not
    bit-identical: batches of other widths round differently and the adaptive steps carry
    that to the solve's tolerance (0.51 um at 3 samples of the 100 ms cycle, t = 11.6 ms,
    <0.5 um elsewhere; the model's own error at rtol 1e-6 is 0.1-0.5 um). A
    mishandled end of the shorter cycle would be off by the lift's slope times the shift
    (mm), far above the 1 um allowed."""
    op2 = OperatingPoint(80.0, 100.0, 0.25, 5.0, oil_psi=90.0)
    r1, _ = synthesize(TRUE, OP, 1)
    r2, _ = synthesize(TRUE, op2, 1)
    props = default_properties(("c_f",))
    sels = [select_cycles(r1, None, "a"), select_cycles(r2, None, "b")]

    def residuals(selections):
        groups = build_groups(selections)
        k = len(selections)
        m = FitModel(base=TRUE, props=props, groups=groups, n_rec=k, n_phys=1,
                   nuis_index=tuple(("offset", r) for r in range(k)), cycle_kinds=("shift",),
                   n_cycles=k, warmup="recording", loss="l2", robust_scale_mm=0.05)
        u = jnp.concatenate([to_unconstrained(TRUE, props), jnp.full(k, 0.01),
                             jnp.full(k, -0.3)])  # offsets 0.01 mm, shifts -0.15 ms
        r = np.asarray(eqx.filter_jit(lambda mm, v: mm.residuals(v))(m, u))
        return groups, r.reshape(k, -1), np.asarray(groups[0].mask)

    groups, both, mask = residuals(sels)
    assert len(groups) == 1 and both.shape == (2, 2500)
    assert mask[0].sum() == 600 and mask[1].sum() == 2500
    assert np.all(both[0, 600:] == 0.0)
    _, alone1, _ = residuals(sels[:1])
    _, alone2, _ = residuals(sels[1:])
    np.testing.assert_allclose(both[0, :600], alone1[0], atol=1e-3)
    np.testing.assert_allclose(both[1], alone2[0], atol=1e-3)
    assert np.max(np.abs(alone1)) > 1e-3  # the shift moves the model: not a trivial check


def test_settings_rejected():
    with pytest.raises(EpvaError, match="unknown method"):
        fitting.fit([], None, FitSettings(method="newton"))
    with pytest.raises(EpvaError, match="unknown nuisance"):
        fitting.fit([], None, FitSettings(nuisance=("gain",)))
    with pytest.raises(EpvaError, match="at least one recording"):
        fitting.fit([], None, FitSettings())


# ------------------------------------------------------------------ CLI


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "epvajax", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


@pytest.mark.slow
def test_cli_synth_fit_json_plot_params_round_trip(tmp_path):
    f = tmp_path / "r.csv"
    p = _cli("synth", "--supply-psi", "80", "--period-ms", "24", "--duty", "0.25",
             "--lag-ms", "5", "--oil-psi", "90", "--preset", "bench", "--noise-mm", "0.015",
             "--seed", "4", "--set", f"c_f={float(TRUE.c_f) * 1.05}", "--out", str(f))
    assert p.returncode == 0, p.stderr
    rec, meta = read_bench_csv(f)
    assert meta["synthetic"] is True and meta["imperfections"]["noise_mm"] == 0.015
    assert meta["true_parameters"]["c_f"] == pytest.approx(float(TRUE.c_f) * 1.05)
    out, png = tmp_path / "res.json", tmp_path / "rep.png"
    p = _cli("fit", str(f), "--free", "c_f", "--max-cycles", "1", "--cycle-nuisance", "none",
             "--json", "--out", str(out), "--plot", str(png))
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    est = doc["parameters"]["c_f"]
    assert est["ci95"][0] < est["value"] < est["ci95"][1]
    assert abs(est["value"] - float(TRUE.c_f) * 1.05) < 4 * est["stderr"]
    assert doc["converged"] is True and 0.010 < doc["rmse_mm"] < 0.020
    assert "\x1b" not in p.stderr  # no progress display when not a terminal
    assert json.loads(out.read_text())["parameters"]["c_f"]["value"] == est["value"]
    assert png.stat().st_size > 10_000
    # the result feeds back into synth
    g = tmp_path / "again.csv"
    p = _cli("synth", "--supply-psi", "80", "--period-ms", "24", "--duty", "0.25",
             "--lag-ms", "5", "--params", str(out), "--out", str(g))
    assert p.returncode == 0, p.stderr
    _, meta2 = read_bench_csv(g)
    assert meta2["true_parameters"]["c_f"] == est["value"]


@pytest.mark.parametrize("content",
                         ["", "time_s,lift_mm,sol1_cmd,sol2_cmd\n", "\x00\x01\x02binary"])
def test_cli_fit_bad_file_one_line_exit_2(tmp_path, content, capsys):
    from epvajax.cli import main

    f = tmp_path / "bad.csv"
    f.write_bytes(content.encode())
    before = f.read_bytes()
    rc = main(["fit", str(f), "--out", str(tmp_path / "out.json"), "--no-compile-cache"])
    assert rc == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("epvajax: error: ") and "bad.csv" in lines[0]
    assert f.read_bytes() == before
    assert not (tmp_path / "out.json").exists()


def test_cli_fit_missing_and_directory(tmp_path, capsys):
    from epvajax.cli import main

    for target, msg in [(tmp_path / "none.csv", "no such file"), (tmp_path, "is a directory")]:
        assert main(["fit", str(target), "--no-compile-cache"]) == 2
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_gauss_newton_step_and_distance_on_a_linear_problem():
    """On a linear least-squares problem r(u) = A u - b the undamped Gauss-Newton step lands
    on the exact minimiser, and the Mahalanobis distance is sqrt(g^T (A^T A)^-1 g / s^2)."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(40, 3))
    b = rng.normal(size=40)
    u0 = np.array([0.5, -1.0, 2.0])
    r0 = a @ u0 - b
    u_star = np.linalg.lstsq(a, b, rcond=None)[0]
    step = np.asarray(fitting.gauss_newton_step(a, r0))
    np.testing.assert_allclose(u0 + step, u_star, rtol=1e-10, atol=1e-12)
    d, se = fitting.gauss_newton_distance(a, r0, n_obs=40)
    s2 = float(r0 @ r0) / 37
    cov = s2 * np.linalg.inv(a.T @ a)
    d_expect = np.sqrt((u_star - u0) @ np.linalg.inv(cov) @ (u_star - u0))
    assert d == pytest.approx(d_expect, rel=1e-9)
    np.testing.assert_allclose(se, np.sqrt(np.diag(cov)), rtol=1e-9)

"""The exhaust control loop (Secs. 4.3.4, 4.4, 4.5) and its CLI."""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as ep
from epvajax.cli._control_exhaust import add_parsers
from epvajax.exhaust import control_exhaust, default_settings, exhaust_lags, make_config, run
from epvajax.units import MM


def _parser():
    ap = argparse.ArgumentParser(prog="epvajax")
    sub = ap.add_subparsers(dest="command")
    ctl = sub.add_parser("control").add_subparsers(dest="which")
    add_parsers(ctl)
    return ap


def test_cli_parsers_have_the_options():
    a = _parser().parse_args(["control", "exhaust", "--rpm", "600", "--supply-psi", "120",
                              "--reference", "11,6,8,11", "--cycles-per-step", "5",
                              "--back-pressure", "chamber", "--noise-mm", "0.05", "--seed",
                              "3", "--json", "--plot", "x.png", "--plant", "level_two"])  # fmt: skip
    assert (a.rpm, a.supply_psi, a.reference, a.cycles_per_step) == (600.0, 120.0, "11,6,8,11", 5)
    assert (a.back_pressure, a.noise_mm, a.seed, a.json, a.plot) == ("chamber", 0.05, 3, True, "x.png")
    assert a.plant == "level_two"
    assert _parser().parse_args(["control", "exhaust", "--plant", "level_one"]).plant == "level_one"
    b = _parser().parse_args(["control", "exhaust-lags", "--lifts", "6,8", "--back-psi", "50"])
    assert (b.lifts, b.supply_psi, b.back_psi) == ("6,8", 120.0, 50.0)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--reference", "a,b"], "comma-separated"),
        (["--reference", "-3"], "reference"),
        (["--noise-mm", "-1"], "noise"),
        (["--rpm", "20000"], "rpm"),
        (["--cycles-per-step", "0"], "cycles-per-step"),
    ],
)
def test_cli_bad_input_is_one_line_error(argv, match):
    a = _parser().parse_args(["control", "exhaust", *argv])
    with pytest.raises(ValueError, match=match) as e:
        a.func(a)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_closed_loop_tracks_within_the_cycle_and_json(capsys):
    a = _parser().parse_args(["control", "exhaust", "--reference", "11,6", "--cycles-per-step",
                              "4", "--json"])  # fmt: skip
    assert a.func(a) == 0
    res = json.loads(capsys.readouterr().out)
    assert [c["cycle"] for c in res["cycles"]] == list(range(1, 9))
    for key in ("reference_mm", "peak_lift_mm", "lag_ms", "back_pressure_psi"):
        assert all(np.isfinite(c[key]) for c in res["cycles"])
    errs = np.array([c["peak_lift_mm"] - c["reference_mm"] for c in res["cycles"]])
    # the feedforward acts within the cycle: the first cycle at 6 mm after 11 mm is close
    assert abs(errs[4]) < 0.6
    assert np.max(np.abs(errs)) < 0.8
    assert res["kalman"]["max_abs_error_mm"] < 0.3
    assert res["prediction"]["max_abs_error_mm"] < 0.8
    # the back pressure varies cycle to cycle around 55 psi
    bp = [c["back_pressure_psi"] for c in res["cycles"]]
    assert 40 < min(bp) < max(bp) < 72 and max(bp) - min(bp) > 2


@pytest.mark.slow
def test_run_vmaps_over_keys_and_does_not_recompile():
    cfg = make_config(ep.default_params("exhaust"), default_settings(), full_cycle=False)
    refs = jnp.array([8e-3, 8e-3])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    out = jax.jit(jax.vmap(lambda k: run(cfg, refs, k).peak))(keys)
    assert out.shape == (3, 2)
    assert np.all(np.abs(np.asarray(out) - 8e-3) < 0.8e-3)
    # same shapes, new values: the jitted run is reused
    before = run._cached._cache_size() if hasattr(run, "_cached") else None
    run(cfg, refs, keys[0])
    run(cfg, refs * 1.1, keys[1])
    if before is not None:
        assert run._cached._cache_size() == before + 1


@pytest.mark.slow
def test_lag_table_increases_with_lift_and_is_near_the_thesis():
    rows = exhaust_lags([6.0, 8.0, 10.0])
    lags = [r["lag_ms"] for r in rows]
    assert lags[0] < lags[1] < lags[2]
    # calibrated to 3.8 / 4.1 / 4.8 ms (Fig 4.19); the level-two plant reaches ~0.2 ms
    assert np.max(np.abs(np.array([r["open_loop_lag_ms"] for r in rows]) - [3.8, 4.1, 4.8])) < 0.25
    for r in rows:  # the predictive lag gives the lift it was asked for
        assert abs(r["peak_lift_mm"] - r["lift_mm"]) < 0.4


@pytest.mark.slow
def test_known_state_pdc_holds_the_peak_against_back_pressure():
    p0 = ep.replace_params(ep.default_params("exhaust"), dt2=0.0)
    res, out = control_exhaust(reference_mm=[11.0], cycles_per_step=6, params=p0, source="true",
                               use_icp=False, noise_mm=0.0, seed=4)  # fmt: skip
    pk = np.asarray(out.peak) / MM
    assert np.max(np.abs(pk - 11.0)) < 0.4
    assert np.ptp(np.asarray(out.back_pressure)) > 0


def test_table_lag_interpolates_and_holds_at_the_ends():
    from types import SimpleNamespace

    from epvajax.exhaust import table_lag

    cfg = SimpleNamespace(table_lift=jnp.array([6e-3, 8e-3, 10e-3]),
                          table_lag=jnp.array([3.6e-3, 4.2e-3, 4.9e-3]))
    got = table_lag(cfg, jnp.array([7e-3, 9.5e-3, 4e-3, 12e-3]))
    np.testing.assert_allclose(got, [3.9e-3, 4.725e-3, 3.6e-3, 4.9e-3], rtol=1e-12)


@pytest.mark.slow
def test_table_feedforward_tracks_a_repeatable_back_pressure_and_not_a_varying_one():
    """The bench's real-time scheme (offline lag table + PI, Secs. 4.5, 5.4): with the
    chamber at the same pressure every cycle it tracks like the predictive loop and closes
    the valve at the wanted time; with the chamber's 0-14.5 psi drops it cannot follow them
    within the cycle."""
    quiet = ep.exhaust.replace_settings(default_settings(), chamber_var=0.0)
    kw = dict(rpm=600, supply_psi=120, reference_mm=[8, 6, 10], cycles_per_step=6,
              back_pressure="chamber", seed=0, feedforward="table")
    r, out = control_exhaust(settings=quiet, closing_ms=56.0, **kw)
    steps = r["summary"]["steps"]
    # closing timing by the predetermined delta_2 per lift (L987): on the reference
    np.testing.assert_allclose(np.asarray(out.closing), 56e-3, atol=0.1e-3)
    assert np.ptp(np.asarray(out.s1_off)) > 0.4e-3  # solenoid 1 released earlier at 10 mm
    assert all(s["first_cycle_error_mm"] < 0.3 for s in steps)
    assert r["summary"]["steady_state_max_abs_error_mm"] < 0.3
    assert not np.any(np.asarray(out.fired_by_prediction))  # no prediction in the cycle
    lags = np.asarray(out.lag) / 40e-6
    np.testing.assert_allclose(lags, np.round(lags), atol=1e-6)  # on the sample grid
    r2, _ = control_exhaust(**kw)
    assert r2["summary"]["steady_state_max_abs_error_mm"] > 1.0

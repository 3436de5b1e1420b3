"""Gradient tuning of the exhaust loop: the tuning space, the seed rule, gains files in the
CLI, and the smoothed loop's gradient against central differences of the same cost."""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax import EpvaError, default_params
from epvajax.cli._control_exhaust import add_parsers
from epvajax.exhaust import (
    default_settings,
    make_config,
    nominal_chamber_mass,
    replace_settings,
    run,
    run_with_draws,
    with_settings,
)
from epvajax.tune import (
    EXHAUST_TUNABLE,
    ExhaustTuneSettings,
    exhaust_cost,
    exhaust_from_unconstrained,
    exhaust_settings_with,
    exhaust_to_unconstrained,
    exhaust_value_and_grad,
    write_gains,
)
from epvajax.units import MM

#: Central-difference step in the tuning space (log of the gains, mm of the offset): small
#: enough that the cost is locally linear (the segment switches of the estimator and the
#: predictor make small jumps), large enough against the loop's round-off.
FD_STEP = 1e-3


def _parser():
    ap = argparse.ArgumentParser(prog="epvajax")
    sub = ap.add_subparsers(dest="command")
    add_parsers(sub.add_parser("control").add_subparsers(dest="which"))
    return ap


def test_tuning_space_round_trips_and_is_log_for_positive_settings():
    s = replace_settings(default_settings(), ff_offset=0.3 * MM, ff_slope=-0.05)
    th = exhaust_to_unconstrained(s, EXHAUST_TUNABLE)
    assert float(th["kp"]) == pytest.approx(np.log(float(s.kp)))
    assert float(th["ff_offset"]) == pytest.approx(0.3)
    assert float(th["ff_slope"]) == pytest.approx(-0.5)
    back = exhaust_from_unconstrained(th, default_settings())
    for k in EXHAUST_TUNABLE:
        assert float(getattr(back, k)) == pytest.approx(float(getattr(s, k)), rel=1e-12)


def test_hand_settings_leave_the_set_point_unchanged_bit_for_bit():
    s = default_settings()
    r = jnp.asarray([6.0, 8.0, 10.37]) * MM
    assert np.array_equal(np.asarray(s.ff_setpoint(r)), np.asarray(r))
    s2 = replace_settings(s, ff_offset=0.1 * MM, ff_slope=0.5)
    assert float(s2.ff_setpoint(10 * MM)) == pytest.approx(10.1 * MM + 0.5 * 2 * MM)


@pytest.mark.parametrize("seeds, match", [((10_000,), "evaluation seed"), ((-1,), "non-negative")])
def test_tuning_refuses_evaluation_seeds(seeds, match):
    with pytest.raises(EpvaError, match=match):
        exhaust_cost({}, ExhaustTuneSettings(), seeds)
    with pytest.raises(EpvaError, match=match):
        exhaust_value_and_grad(ExhaustTuneSettings(), seeds)


def test_settings_check_names_the_bad_field():
    with pytest.raises(EpvaError, match="not tunable"):
        ExhaustTuneSettings(tunable=("kp", "bore")).check()
    with pytest.raises(EpvaError, match="case"):
        ExhaustTuneSettings(cases=("cylinder",)).check()
    with pytest.raises(EpvaError, match="tuning seeds"):
        ExhaustTuneSettings(seeds=(3, 12_000)).check()


def test_gains_values_unknown_name_is_one_line():
    with pytest.raises(EpvaError, match="unknown exhaust setting 'ki_lift'") as e:
        exhaust_settings_with({"ki_lift": 1.0}, source="g.json")
    assert "\n" not in str(e.value)
    s = exhaust_settings_with({"kp": 0.5, "ff_offset": 1e-4})
    assert float(s.kp) == 0.5 and float(s.ff_offset) == 1e-4


@pytest.mark.parametrize("valve, settings, match", [
    ("intake", {"kp": 0.3}, "intake valve, not the exhaust"),
    ("exhaust", {"kp_lift": 0.3}, "unknown exhaust setting 'kp_lift'"),
])  # fmt: skip
def test_cli_refuses_a_gains_file_for_the_other_valve_or_unknown_settings(
    tmp_path, valve, settings, match
):
    path = tmp_path / "gains.json"
    write_gains(path, valve, 600.0, "level_two", settings, {})
    a = _parser().parse_args(["control", "exhaust", "--gains", str(path)])
    with pytest.raises(EpvaError, match=match) as e:
        a.func(a)
    assert "\n" not in str(e.value)


def test_cli_gains_missing_file_is_an_os_error(tmp_path):
    a = _parser().parse_args(["control", "exhaust", "--gains", str(tmp_path / "no.json")])
    with pytest.raises(OSError):
        a.func(a)


def _fd_check(vg, theta, step):
    """(gradient, central differences) of the cost ``vg`` at ``theta``."""
    _, g = vg(theta)
    fd = {}
    for k in theta:
        up, dn = dict(theta), dict(theta)
        up[k], dn[k] = theta[k] + step, theta[k] - step
        fd[k] = (float(vg(up)[0]) - float(vg(dn)[0])) / (2 * step)
    return np.array([float(g[k]) for k in theta]), np.array([fd[k] for k in theta])


@pytest.mark.slow
def test_level_two_smoothed_cost_gradient_matches_central_differences():
    ts = ExhaustTuneSettings(cases=("chamber",), seeds=(0, 1), cycles_per_step=2)
    theta = exhaust_to_unconstrained(
        replace_settings(default_settings(), noise=0.1 * MM), EXHAUST_TUNABLE)
    g, fd = _fd_check(exhaust_value_and_grad(ts, ts.seeds), theta, FD_STEP)
    assert np.linalg.norm(g) > 0
    assert np.all(np.abs(g - fd) <= 0.05 * np.linalg.norm(g)), (g, fd)


@pytest.mark.check
def test_level_one_smoothed_loop_gradient_matches_central_differences():
    """Two cycles (8 -> 10 mm) of one run on the level-one chamber plant: the forward-mode
    derivative of the summed squared peak errors along the PI, estimator and feedforward
    tunables against central differences (common random numbers)."""
    params, s = default_params("exhaust"), default_settings()
    # the controller's model: the level-two plant's, with its back-pressure fit (no
    # level-one set-up solves; the check is of the derivative, not of the model)
    c2 = make_config(params, s, kind="chamber", full_cycle=False)
    cfg = make_config(params, s, kind="chamber", plant="level_one", actuator=c2.p2,
                      model=c2.model, p_fit=float(c2.p_fit), sens=c2.sens,
                      full_cycle=False)  # fmt: skip
    cfg = dataclasses.replace(cfg, smooth=True)
    refs = jnp.asarray([8.0, 10.0]) * MM
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    draws = jax.random.uniform(k1, (2,)) * cfg.settings.chamber_var
    noise = cfg.settings.noise * jax.random.normal(k2, (2, cfg.n_window))
    names = ("ki", "kf_qv", "ff_offset")
    theta = exhaust_to_unconstrained(cfg.settings, names)
    m0 = nominal_chamber_mass(cfg)

    def cost(th):
        c = with_settings(cfg, exhaust_from_unconstrained(th, cfg.settings))
        out = run_with_draws(c, refs, draws, noise, jnp.full(2, cfg.settings.lag_max), m0)
        return jnp.sum(((out.peak - refs) / MM) ** 2)

    @jax.jit
    def vg(th):
        basis = {k: {j: jnp.float64(j == k) for j in th} for k in th}
        tans = {k: jax.jvp(cost, (th,), (basis[k],)) for k in th}
        return tans[names[0]][0], {k: t[1] for k, t in tans.items()}

    g, fd = _fd_check(vg, theta, FD_STEP)
    assert np.linalg.norm(g) > 0, "fired by the fallback or at once: no derivative to check"
    assert np.all(np.abs(g - fd) <= 0.05 * np.linalg.norm(g)), (g, fd)


@pytest.mark.check
def test_smooth_loop_fires_within_a_sample_of_the_real_time_loop_and_settings_reach_it():
    """The smooth loop's firing times stay within about a sample of the real-time loop's
    (same draws), and a feedforward offset put in by :func:`with_settings` raises the lift."""
    cfg = make_config(default_params("exhaust"), default_settings(), kind="blowdown",
                      full_cycle=False)  # fmt: skip
    refs = jnp.asarray([11.0, 6.0, 8.0]) * MM
    hard = run(cfg, refs, jax.random.PRNGKey(10_000))
    soft = run(dataclasses.replace(cfg, smooth=True), refs, jax.random.PRNGKey(10_000))
    dt = float(cfg.settings.dt)
    assert np.all(np.abs(np.asarray(soft.lag - hard.lag)) <= 1.5 * dt)
    tuned = run(with_settings(cfg, replace_settings(cfg.settings, ff_offset=0.5 * MM)), refs,
                jax.random.PRNGKey(10_000))
    assert float(jnp.mean(tuned.peak - hard.peak)) > 0.2 * MM

"""Gradient tuning of the intake loop: the seed rule, gains files, the smoothed pieces of the
loop, the cost's masks, the CLI's error paths (fast); the closed-loop gradient against
central differences and a real tune (the ``check`` tier: ``make checks``)."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as ej
from epvajax import EpvaError
from epvajax.cli import main
from epvajax.intake import (
    CurrentShape,
    IntakeSettings,
    LevelTwoPlant,
    Schedule,
    Variation,
    delta1_exact,
    mit_window,
)
from epvajax.tune import (
    EVAL_SEED_MIN,
    FLOOR_TUNABLE,
    LINEAR_TUNABLE,
    IntakeProblem,
    IntakeTuneSettings,
    TuneResult,
    apply_gains,
    calibrate_slope_mean,
    cost_terms,
    evaluate_intake,
    evaluation_seeds,
    from_unconstrained,
    make_cost,
    read_gains,
    seed_keys,
    to_unconstrained,
    tuning_seeds,
    write_gains,
)

#: Central-difference step in the log space of the tuned values (a relative step of 1e-3).
FD_STEP = 1e-3


def test_seed_rule_separates_tuning_from_evaluation():
    assert tuning_seeds([0, 9999]) == (0, 9999)
    assert evaluation_seeds([EVAL_SEED_MIN]) == (EVAL_SEED_MIN,)
    with pytest.raises(EpvaError, match="evaluation seed"):
        tuning_seeds([3, 10000])
    with pytest.raises(EpvaError, match="tuning seed"):
        evaluation_seeds([10001, 42])
    with pytest.raises(EpvaError, match="tuning seed"):  # refused before any work
        evaluate_intake(None, IntakeSettings(), [5])
    with pytest.raises(EpvaError, match="evaluation seed"):
        IntakeTuneSettings(runs=2, seeds=(1, 20000))


def test_tune_settings_refuse_bad_values():
    for kw in (dict(runs=0), dict(plant="level_3"), dict(weights=(1.0, -1.0, 0.0)),
               dict(cycles_per_step=1), dict(rpm=50.0), dict(seeds=(1, 2, 3), runs=2)):
        with pytest.raises(EpvaError, match="IntakeTuneSettings"):
            IntakeTuneSettings(**kw)


def test_gains_file_round_trip_and_refusals(tmp_path):
    path = tmp_path / "g.json"
    write_gains(path, "intake", 1200, "level_one", {"ki_lift": 0.7, "conv_cycles": 4},
                {"runs": 2})
    valve, vals, meta = read_gains(path)
    assert valve == "intake" and vals == {"ki_lift": 0.7, "conv_cycles": 4.0}
    assert meta["rpm"] == 1200.0 and meta["tuned_for"] == {"runs": 2}
    assert meta["epvajax_version"] == ej.__version__
    s = apply_gains(IntakeSettings(), vals, valve=valve, expected_valve="intake")
    assert s.ki_lift == 0.7 and s.conv_cycles == 4 and isinstance(s.conv_cycles, int)
    with pytest.raises(EpvaError, match="exhaust valve"):
        apply_gains(IntakeSettings(), vals, valve="exhaust", expected_valve="intake")
    for bad in ({"nope": 1.0}, {"feedforward": 1.0}, {"step": 1.0}):
        with pytest.raises(EpvaError, match="unknown|not a tunable"):
            apply_gains(IntakeSettings(), bad, valve="intake", expected_valve="intake")
    (tmp_path / "bad.json").write_text(json.dumps({"valve": "intake", "settings": {"a": "x"}}))
    with pytest.raises(EpvaError, match="settings.a"):
        read_gains(tmp_path / "bad.json")


def test_tune_result_writes_its_gains_file(tmp_path):
    """Either valve's :class:`TuneResult` writes the gains file of what it holds."""
    for valve, settings in (("intake", {"ki_lift": 0.6}), ("exhaust", {"ki": 0.3})):
        res = TuneResult(valve=valve, rpm=600.0, plant="level_one", settings=None,
                         values=settings, hand={k: 1.0 for k in settings},
                         history=np.array([2.0, 1.0]), wall_s=np.array([0.1, 0.2]),
                         compile_s=0.0, cost_before=2.0, cost_after=1.0,
                         tuned_for={"runs": 3})
        doc = res.write(tmp_path / f"{valve}.json")
        assert doc == {**res.gains(), "epvajax_version": ej.__version__}
        got_valve, vals, meta = read_gains(tmp_path / f"{valve}.json")
        assert (got_valve, vals, meta["rpm"], meta["plant"]) == (valve, settings, 600.0,
                                                                  "level_one")
        assert meta["tuned_for"] == {"runs": 3}
        ax = res.plot().axes[0]
        assert ax.get_title() == f"{valve} tuning: smoothed cost"
        assert np.array_equal(ax.lines[0].get_ydata(), res.history)


def test_log_parametrisation_round_trip():
    s = IntakeSettings(ki_lift=0.4)
    th = to_unconstrained(s, ("ki_lift", "kp_lift", "gamma1_open"))
    assert float(jnp.exp(th["kp_lift"])) == pytest.approx(0.01)  # hand 0 starts small
    s2 = from_unconstrained(th, s, smooth=True)
    assert s2.smooth and not s.smooth
    assert float(s2.ki_lift) == pytest.approx(0.4) and float(s2.gamma1_open) == pytest.approx(0.6)


def test_signed_slope_mean_is_tuned_linearly():
    s = IntakeSettings(slope_mean=-0.2, ki_lift=0.4)
    th = to_unconstrained(s, ("slope_mean", "ki_lift"))
    assert float(th["slope_mean"]) == pytest.approx(-0.2 / LINEAR_TUNABLE["slope_mean"])
    s2 = from_unconstrained(dict(th, slope_mean=th["slope_mean"] + 0.5), s, smooth=False)
    assert float(s2.slope_mean) == pytest.approx(-0.2 + 0.5 * LINEAR_TUNABLE["slope_mean"])
    assert float(s2.ki_lift) == pytest.approx(0.4)
    with pytest.raises(EpvaError, match="IntakeTuneSettings.free: nope"):
        IntakeTuneSettings(free=("ki_lift", "nope"))
    assert IntakeTuneSettings(free=("slope_mean",)).free_names == ("slope_mean",)


def test_sensitivity_floor_is_tunable_on_request_in_log_space():
    s = IntakeSettings()
    assert "lift_gain_floor" not in IntakeTuneSettings().free_names
    ts = IntakeTuneSettings(free=FLOOR_TUNABLE + ("ki_lift",))
    th = to_unconstrained(s, ts.free_names)
    assert float(th["lift_gain_floor"]) == pytest.approx(np.log(1.0 / 3.0))
    s2 = from_unconstrained(dict(th, lift_gain_floor=jnp.log(0.5)), s, smooth=False)
    assert float(s2.lift_gain_floor) == pytest.approx(0.5)


def _slope_after(s, samples):
    """The step transfer's slope (s/m) after ``samples`` of (peak lift m, lag error s)."""
    from types import SimpleNamespace

    from epvajax.intake._loop import feedforward_slope

    state = SimpleNamespace(fe=jnp.zeros(5))
    for y, e in samples:
        det = SimpleNamespace(pts=SimpleNamespace(y_peak=jnp.float64(y)))
        fe, slope = feedforward_slope(s, state, jnp.float64(e), det, jnp.float64(0.0), True)
        state = SimpleNamespace(fe=fe)
    return float(slope)


def test_step_transfer_shrinks_towards_its_prior_mean():
    # one lift seen: no data on the slope, the prior mean is the slope (0 by default)
    base = dict(slope_memory=1e9, slope_prior=1e-3)
    assert _slope_after(IntakeSettings(**base), [(9e-3, 1e-4)]) == 0.0
    assert _slope_after(IntakeSettings(**base, slope_mean=0.3), [(9e-3, 1e-4)]) == (
        pytest.approx(0.3))
    # two lifts 3 mm apart, data slope 0.1 s/m: the posterior mean of the two, weights
    # s_yy = 4.5e-6 m^2 and n prior^2 = 2e-6 m^2
    pts = [(9e-3, 1e-4), (6e-3, 1e-4 - 0.1 * 3e-3)]
    for mean in (0.0, 0.3, -0.2):
        want = (0.1 * 4.5e-6 + 2e-6 * mean) / (4.5e-6 + 2e-6)
        got = _slope_after(IntakeSettings(**base, slope_mean=mean), pts)
        assert got == pytest.approx(want, rel=1e-9)
    assert _slope_after(IntakeSettings(slope_memory=0.0, slope_mean=0.3), pts) == 0.0  # off


def test_slope_calibration_rounds_reach_the_plants_slope(monkeypatch):
    """The rounds of calibrate_slope_mean, on a stand-in loop whose final fitted slope is
    the posterior mean of a data slope of 0.2 s/m and the prior (equal weights)."""
    from epvajax.tune import _prior

    def fake_records(problem, settings, keys):
        n = keys.shape[0]
        closed = np.r_[[False] * 2, [True] * 6]
        slope = np.where(closed, 0.5 * (float(settings.slope_mean) + 0.2), np.nan)
        slope[-1] = np.nan  # a last cycle without a finite slope: the one before counts
        z = np.zeros(8)
        one = dict(closed=closed, feedforward_slope=slope, reference=z + 9e-3, peak=z + 9e-3,
                   lag=z, t_on1=z, t_off1=z)
        return {k: np.tile(v, (n, 1)) for k, v in one.items()}

    monkeypatch.setattr(_prior, "hard_records", fake_records)
    monkeypatch.setattr(_prior, "hard_cost",  # cost_terms has its own test; eager it is slow
                        lambda rec, pr, w: float(np.mean((rec["reference"] - rec["peak"])**2)))
    problem = IntakeProblem(plant=None, model=None, settings=IntakeSettings(slope_memory=60.0),
                            schedule=Schedule(lift=jnp.asarray([9e-3, 6e-3]), opening=None,
                                              closing=None, per=jnp.asarray(3), open_lift=None),
                            on_time=None, n_cycles=8, per=3)
    keys = jnp.zeros((2, 2), dtype=jnp.uint32)
    mean, hist = calibrate_slope_mean(problem, keys, rounds=2)
    assert [h["prior"] for h in hist] == pytest.approx([0.0, 0.1])
    assert mean == pytest.approx(0.15) and hist[0]["switched"] == 2
    assert hist[0]["hard_cost"] == pytest.approx(0.0)  # every peak on its reference
    # two plants (data slopes 0.2 and 0.4 s/m): the mean over both plants' runs
    monkeypatch.setattr(_prior, "stack_problems", lambda problems: len(problems))
    monkeypatch.setattr(_prior, "hard_records_plants", lambda n, s, k: {
        key: np.stack([v, v + (0.1 if key == "feedforward_slope" else 0.0)])
        for key, v in fake_records(None, s, k).items()})
    mean2, hist2 = calibrate_slope_mean([problem, problem], keys, rounds=1)
    assert len(hist2[0]["slopes"]) == 4 and hist2[0]["switched"] == 4
    assert mean2 == pytest.approx(0.5 * (0.1 + 0.2))  # at prior 0: 0.5 (0 + 0.2 or 0.4)
    with pytest.raises(EpvaError, match="step transfer is off"):
        calibrate_slope_mean(eqx.tree_at(lambda p: p.settings.slope_memory, problem, 0.0),
                             keys)
    with pytest.raises(EpvaError, match="rounds"):
        calibrate_slope_mean(problem, keys, rounds=0)
    with pytest.raises(EpvaError, match="slope_rounds"):
        IntakeTuneSettings(slope_rounds=-1)


def test_slope_calibration_turns_an_absent_step_transfer_on(monkeypatch):
    """Hand settings without a step transfer (5000 rpm): the rounds run with it on at
    SLOPE_MEMORY, slope_memory joins the values (hand 0), the cost before is the hand
    settings' own run, and the hand settings come back if the calibrated ones are worse."""
    from epvajax.intake._reduction import SLOPE_MEMORY
    from epvajax.tune import _tune, tune_intake

    seen = {}

    def fake_calibrate(problem, keys, rounds, weights):
        seen["memory"] = float(problem.settings.slope_memory)
        return -0.05, [dict(prior=0.0, slopes=[-0.05], hard_cost=9.0, switched=1)]

    def fake_cost(cost_of_calibrated):
        return lambda s, pr, k, w: (cost_of_calibrated if float(s.slope_memory) > 0 else 1.0)

    monkeypatch.setattr(_tune, "calibrate_slope_mean", fake_calibrate)
    problem = IntakeProblem(plant=None, model=None, settings=IntakeSettings(slope_memory=0.0),
                            schedule=Schedule(lift=jnp.asarray([9e-3, 6e-3]), opening=None,
                                              closing=None, per=jnp.asarray(3), open_lift=None),
                            on_time=None, n_cycles=8, per=3)
    ts = IntakeTuneSettings(runs=1, cycles_per_step=3, iters=0, free=("slope_mean",),
                            slope_rounds=1)
    monkeypatch.setattr(_tune, "_hard_cost", fake_cost(0.5))
    res = tune_intake(ts, problem=problem, progress=False)
    assert seen["memory"] == SLOPE_MEMORY
    assert res.values == {"slope_mean": pytest.approx(-0.05), "slope_memory": SLOPE_MEMORY}
    assert res.hand == {"slope_mean": 0.0, "slope_memory": 0.0}
    assert (res.cost_before, res.cost_after) == (1.0, 0.5)  # not round 1's 9.0
    assert float(res.settings.slope_memory) == SLOPE_MEMORY
    monkeypatch.setattr(_tune, "_hard_cost", fake_cost(2.0))  # worse: the hand settings
    res = tune_intake(ts, problem=problem, progress=False)
    assert res.values == res.hand and float(res.settings.slope_memory) == 0.0


def test_cost_masks_pick_the_first_cycle_after_each_change():
    # one run: 2 open cycles, then per = 3 cycles at each of 9, 6, 10 mm
    per, refs = 3, np.array([9.0, 6.0, 10.0])
    closed = np.r_[[False] * 2, [True] * 9]
    ref = np.r_[[9.0] * 2, np.repeat(refs, per)] * 1e-3
    peak = ref.copy()
    peak[2 + per] -= 0.3e-3  # first cycle at 6 mm: 0.3 mm short
    peak[2 + 2 * per] += 0.6e-3  # first cycle at 10 mm: 0.6 mm over
    peak[2 + per + 2] += 0.1e-3  # a steady cycle at 6 mm
    z = np.zeros(11)
    rec = {k: jnp.asarray(v)[None] for k, v in dict(
        closed=closed, reference=ref, peak=peak, lag=z, t_on1=z, t_off1=z).items()}
    t = jax.jit(cost_terms, static_argnums=(1, 2))(rec, per, 3)
    assert float(t.first) == pytest.approx((0.3**2 + 0.6**2) / 2)
    assert float(t.max_abs_first) == pytest.approx(0.6)
    assert float(t.within_0p5) == pytest.approx(0.5)
    # steady: positions >= per // 2 = 1, i.e. 2 per step, 6 in all, one of 0.1 mm
    assert float(t.steady) == pytest.approx(0.1**2 / 6)


@pytest.mark.slow  # 5-20 s: the bisection's compilation
def test_exact_feedforward_has_the_implicit_derivative():
    p = ej.default_params("bench")
    from epvajax.level_two import level_two_params

    p2 = level_two_params(p, ej.OperatingPoint(80.0, 100.0, 0.25, 5.0, oil_psi=90.0).drive(),
                          air_fraction=0.8)
    f = jax.jit(lambda c, y: delta1_exact(p2, c, y))
    g = jax.jit(jax.grad(f, argnums=(0, 1)))(60.0, 6e-3)
    hc, hy = 1e-3, 1e-7
    fd_c = (f(60.0 + hc, 6e-3) - f(60.0 - hc, 6e-3)) / (2 * hc)
    fd_y = (f(60.0, 6e-3 + hy) - f(60.0, 6e-3 - hy)) / (2 * hy)
    assert float(g[0]) == pytest.approx(float(fd_c), rel=1e-4) and float(g[0]) > 0
    assert float(g[1]) == pytest.approx(float(fd_y), rel=1e-4)


def test_mit_window_ramp_is_continuous_in_the_window_end():
    dt = 40e-6
    t = jnp.arange(800) * dt
    lift = 4e-3 * (1 - jnp.cos(jnp.clip(t - 1e-3, 0.0, None) * 300.0))
    kw = dict(t0=1.0e-3, t_pulse_end=3e-3, y0=0.0, c0=60.0, gamma=2e9, mass=0.2, k_p=2e4,
              f_pulse=300.0, f_free=-50.0, n_window=400)
    run = jax.jit(lambda te, ramp: mit_window(t, lift, t_end=te, **kw, ramp=ramp).c,
                  static_argnums=1)
    edge = 225 * dt  # a sample's time: the hard window takes the sample in or leaves it out
    for ramp, jumps in ((False, True), (True, False)):
        a, b = float(run(edge - 1e-10, ramp)), float(run(edge + 1e-10, ramp))
        assert (abs(a - b) > 1e-9 * abs(a)) == jumps, (ramp, a, b)


@pytest.mark.parametrize("argv", [
    ["tune", "intake", "--runs", "0"],
    ["tune", "intake", "--cycles", "1"],
    ["tune", "intake", "--free", "ki_lift,no_such_gain"],
    ["tune", "intake", "--slope-rounds", "-1"],
    ["tune", "intake", "--out", "/nonexistent/dir/g.json"],
    ["tune", "intake", "--plot", "/nonexistent/dir/c.png"],
])
def test_tune_cli_refuses_bad_arguments_in_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("epvajax: error:"), err


def test_control_intake_refuses_foreign_gains_files(tmp_path, capsys):
    ex = tmp_path / "ex.json"
    write_gains(ex, "exhaust", 1200, "level_one", {"kp": 1.0}, {})
    unk = tmp_path / "unk.json"
    write_gains(unk, "intake", 1200, "level_one", {"no_such_gain": 1.0}, {})
    notjson = tmp_path / "x.json"
    notjson.write_text("{")
    for path, msg in ((ex, "exhaust"), (unk, "no_such_gain"), (notjson, "not JSON")):
        assert main(["control", "intake", "--gains", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err


# ---------------------------------------------------------------------------- check tier

def _level_two_problem(per=3, n_open=9, refs=(9.0, 6.0, 10.0)):
    """A cheap stand-in: the level-two plant of the bench preset at 1200 rpm with a small
    supply drift, jitter and sensor noise; the estimator the plant's own model."""
    from epvajax.intake import bench_air_fraction
    from epvajax.level_two import level_two_params

    p = ej.default_params("bench")
    d = ej.OperatingPoint(80.0, 100.0, 0.25, 5.0, oil_psi=90.0).drive()
    fr = bench_air_fraction(p)
    p2 = level_two_params(p, d, air_fraction=fr)
    var = Variation(supply_sigma=jnp.float64(2000.0), dt1_sigma=jnp.float64(30e-6),
                    dt2_sigma=jnp.float64(30e-6), noise=jnp.float64(15e-6),
                    current_noise=jnp.float64(0.005))
    plant = LevelTwoPlant(p2=p2, a_p=p.a_p, air_fraction=jnp.float64(fr), variation=var,
                          shape=CurrentShape(), n_samples=2500, dt=40e-6)
    s = IntakeSettings(lag_init=5e-3, min_open_cycles=5, conv_rate=0.005, conv_tol=40e-6,
                       slope_memory=10.0)
    n = len(refs)
    sched = Schedule(lift=jnp.asarray(refs) * 1e-3, opening=jnp.full(n, jnp.nan),
                     closing=jnp.full(n, jnp.nan), per=jnp.asarray(per),
                     open_lift=jnp.float64(refs[0] * 1e-3))
    return IntakeProblem(plant=plant, model=p2, settings=s, schedule=sched,
                         on_time=jnp.float64(d.on_time), n_cycles=n_open + n * per, per=per)


#: The tuned values of the slow tests: an MIT gain, the lift PI's integral gain, the step
#: transfer's prior slope (three tangents, one shared compiled cost).
SLOW_NAMES = ("gamma1_open", "ki_lift", "slope_prior")
SLOW_SEEDS = (0, 1)
WEIGHTS = (1.0, 1.0, 0.01)


@pytest.fixture(scope="module")
def l2_cost():
    """The level-two problem, its tuned values and the smoothed cost and gradient, compiled
    once for the module (the tiny tune reuses the compiled gradient)."""
    pr = _level_two_problem()
    th = to_unconstrained(pr.settings, SLOW_NAMES)
    vg, v = make_cost(pr, seed_keys(SLOW_SEEDS), WEIGHTS, smooth=True)
    c, g = vg(th)
    v(th)
    return pr, th, float(c), {k: float(x) for k, x in g.items()}, v


@pytest.mark.check
def test_closed_loop_gradient_matches_central_differences_level_two(l2_cost):
    pr, th, c, g, v = l2_cost
    assert float(v(th)) == pytest.approx(c, rel=1e-12)
    norm = np.sqrt(sum(x * x for x in g.values()))
    assert np.isfinite(norm) and norm > 0 and abs(g["ki_lift"]) > 0
    for k in SLOW_NAMES:
        up = float(v(dict(th, **{k: th[k] + FD_STEP})))
        dn = float(v(dict(th, **{k: th[k] - FD_STEP})))
        fd = (up - dn) / (2 * FD_STEP)
        assert abs(g[k] - fd) <= 0.05 * norm, (k, g[k], fd, norm)


@pytest.mark.check
def test_tiny_tune_writes_gains_that_control_reads(l2_cost, tmp_path, capsys):
    from epvajax.tune import tune_intake

    pr = l2_cost[0]
    ts = IntakeTuneSettings(plant="level_two", runs=2, seeds=SLOW_SEEDS, cycles_per_step=3,
                            iters=2, free=SLOW_NAMES, weights=WEIGHTS)
    res = tune_intake(ts, problem=pr, progress=False)
    assert len(res.history) == 3 and res.cost_after <= res.cost_before
    assert (res.valve, res.rpm, res.plant) == ("intake", 1200.0, "level_two")
    path = tmp_path / "g.json"
    res.write(path)
    valve, vals, meta = read_gains(path)
    assert set(vals) == set(SLOW_NAMES) and meta["tuned_for"]["runs"] == 2
    rc = main(["control", "intake", "--plant", "level_two", "--reference", "9,6",
               "--cycles-per-step", "2", "--gains", str(path), "--json", "--quiet"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["meta"]["gains"]["settings"] == vals

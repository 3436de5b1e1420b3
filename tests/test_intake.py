"""Intake control: detection, MIT rule, feedforward, and the loop on the level-two plant."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax.intake import (
    CurrentShape,
    IntakeSettings,
    LevelTwoPlant,
    Schedule,
    Variation,
    delta1_exact,
    delta1_first_order,
    delta1_hat,
    delta2_first_order,
    detect_points,
    free_return_exact,
    mit_window,
    plot_run,
    return_time_exact,
    run_loop,
    solenoid_current,
    solenoid_delay,
    summarize,
)
from epvajax.intake._detect import free_return_start
from epvajax.intake._feedforward import (
    MAX_PULSE,
    delta1_floored,
    largest_lift_gain,
    lift_gain,
    rise_time,
    saturation_point,
)
from epvajax.intake._plant import _draws, initial_noise_state
from epvajax.intake._variation import correlated_share, predicted_reduction, window_factors
from epvajax.level_two import (
    dominant_rate,
    level_two_cycle,
    peak_after_pulse,
    simulate_level_two,
)
from tests.helpers.intake import bench_level_two

DT = 40e-6
N = 2500
T = jnp.arange(N) * DT


@pytest.fixture(scope="module")
def setup():
    return bench_level_two()


_delay = jax.jit(solenoid_delay)
_sim = jax.jit(simulate_level_two)


def test_solenoid_delay_from_two_step_current():
    for delay in (1.8e-3, 2.5e-3, 3.3e-3):
        i = solenoid_current(T, 1e-3, 26e-3, delay)
        d, de = _delay(T, i, 1e-3)
        assert float(d) == pytest.approx(delay, abs=5e-6)
        assert float(de) == pytest.approx(0.58 * delay, abs=60e-6)  # a flat-topped peak
    # with 10 mA of current-sensor noise: within one sample on average
    rng = np.random.default_rng(1)
    i = solenoid_current(T, 0.0, 25e-3, 2.5e-3)
    ds = [float(_delay(T, i + 0.01 * rng.standard_normal(N), 0.0)[0]) for _ in range(10)]
    assert abs(np.mean(ds) - 2.5e-3) < 40e-6
    assert np.std(ds) < 60e-6


_detect = jax.jit(lambda y, t_off: detect_points(T, y, t_off, 2e-3))


@pytest.mark.parametrize("lag", [2.7e-3, 5e-3])
def test_detected_points_match_the_model(setup, lag):
    _, d, _, p2 = setup
    cyc, y, _ = _sim(p2, lag, d.on_time, T)
    pts = _detect(y, d.on_time)
    assert float(pts.t_start) == pytest.approx(float(cyc.t_start), abs=2e-6)
    assert float(pts.t_peak) == pytest.approx(float(cyc.t_peak), abs=DT)
    assert float(pts.y_peak) == pytest.approx(float(cyc.y_max), abs=20e-6)
    assert float(pts.t_return) == pytest.approx(float(cyc.t_return), abs=10e-6)
    assert float(pts.y_return) == pytest.approx(float(cyc.y_return), abs=2e-6)
    assert float(cyc.t_return) < float(pts.t_point4) < float(cyc.t_damper)
    # with 15 um sensor noise the start point stays unbiased to well under a sample
    rng = np.random.default_rng(2)
    starts = [float(_detect(y + 15e-6 * rng.standard_normal(N), d.on_time).t_start)
              for _ in range(12)]
    assert abs(np.mean(starts) - float(cyc.t_start)) < 25e-6


def _window(p2, lift, pts, c0, gamma, adapt=True):
    """The opening window, with the plain (unnormalised) MIT gain ``gamma``."""
    return mit_window(
        T, lift, t0=pts.t_start, t_end=pts.t_peak, t_pulse_end=5e-3 + p2.dt2, y0=0.0, c0=c0,
        gamma=gamma, mass=p2.mass, k_p=p2.k_p, f_pulse=p2.f_pulse, f_free=p2.f_free,
        n_window=400, adapt=adapt,
    )


def test_mit_sensitivity_filter_is_the_error_gradient(setup):
    """p(t) of Eq. (3.17) is de/dC_m: compare with central differences of the model."""
    _, d, _, p2 = setup
    _, y, _ = _sim(p2, d.lag, d.on_time, T)
    pts = _detect(y, d.on_time)
    f = jax.jit(lambda c: _window(p2, y, pts, c, 0.0, adapt=False))
    c, h = 70.0, 1e-3
    w = f(c)
    fd = (f(c + h).error - f(c - h).error) / (2 * h)
    m = np.isfinite(np.asarray(w.sensitivity))
    np.testing.assert_allclose(np.asarray(w.sensitivity)[m], np.asarray(fd)[m], rtol=1e-5,
                               atol=1e-12)
    assert np.nanmax(np.abs(np.asarray(w.sensitivity))) > 1e-5


@pytest.mark.parametrize("ramp", [False, True])
def test_empty_window_has_zero_rms_and_a_finite_derivative(setup, ramp):
    """A window whose end lies before its start (the level-one plant's closing window on a
    low lift, whose late start falls after point 4) has no samples: RMS 0, and in forward
    mode a zero derivative, not the square root's 0/0 at 0 (NaN through the whole loop)."""
    _, d, _, p2 = setup
    _, y, _ = _sim(p2, d.lag, d.on_time, T)
    pts = _detect(y, d.on_time)

    def rms(t_end, c0):
        return mit_window(
            T, y, t0=pts.t_start, t_end=t_end, t_pulse_end=5e-3 + p2.dt2, y0=0.0, c0=c0,
            gamma=0.0, mass=p2.mass, k_p=p2.k_p, f_pulse=p2.f_pulse, f_free=p2.f_free,
            n_window=400, adapt=False, ramp=ramp).rms_error

    f = jax.jit(lambda a, b: jax.jvp(rms, (a, b), (jnp.float64(1.0), jnp.float64(1.0))))
    empty, d_empty = f(pts.t_start - 3 * DT, jnp.float64(70.0))
    assert float(empty) == 0.0 and float(d_empty) == 0.0
    full, d_full = f(pts.t_peak, jnp.float64(70.0))  # a real window: a real derivative
    assert float(full) > 0 and np.isfinite(float(d_full)) and float(d_full) != 0.0


def test_mit_rule_converges_to_the_plant_damping(setup):
    _, d, _, p2 = setup
    _, y, _ = _sim(p2, d.lag, d.on_time, T)
    pts = _detect(y, d.on_time)
    f = jax.jit(lambda c: _window(p2, y, pts, c, 1e11).c)
    c = 50.0
    for _ in range(8):
        c = f(c)
    assert float(c) == pytest.approx(80.0, rel=2e-3)


def test_feedforward_exact_inverts_the_model(setup):
    _, d, _, p2 = setup
    for y in (5e-3, 9e-3):
        w = jax.jit(delta1_exact)(p2, 80.0, y)
        assert float(peak_after_pulse(p2, w)[0]) == pytest.approx(y, abs=1e-9)
    # Table 5.1 operating point: 9 mm at a 5 ms lag, recovered through (3.18) corrected
    w9 = jax.jit(delta1_exact)(p2, 80.0, 9e-3)
    assert float(delta1_hat(w9, p2.dt1, p2.dt2)) == pytest.approx(5e-3, abs=2e-6)
    # the seat time of stage III agrees with the full cycle's
    cyc = jax.jit(level_two_cycle)(p2, d.lag, d.on_time)
    rt = jax.jit(return_time_exact)(p2, 85.0, cyc.y_return)
    assert float(rt) == pytest.approx(float(cyc.return_time), abs=2e-5)  # v_return ~ 0


def test_feedforward_exact_stays_on_the_rising_branch(setup):
    """An under-damped model's peak after a pulse falls again for pulses past the rise time;
    the inverse must come from the rising branch, and an unreachable lift gives the rise
    time (the largest peak), not the search's upper end."""
    _, _, _, p2 = setup
    c = 30.0  # N s/m: damping ratio ~0.3 on the bench preset's mass and spring
    q = eqx.tree_at(lambda q: q.c_f1, p2, jnp.float64(c))
    t_rise = float(rise_time(q, c))
    assert t_rise < MAX_PULSE / 2  # the bisection's first midpoint is past the rise
    peak = jax.jit(lambda w: peak_after_pulse(q, w)[0])
    y_top = float(peak(t_rise))
    assert float(peak(MAX_PULSE / 2)) < y_top
    ff = jax.jit(delta1_exact)
    for frac in (0.5, 0.9, 0.99):
        w = float(ff(q, c, frac * y_top))
        assert w < t_rise
        assert float(peak(w)) == pytest.approx(frac * y_top, abs=1e-9)
    assert float(ff(q, c, 1.2 * y_top)) == pytest.approx(t_rise, rel=1e-12)


def test_first_order_forms(setup):
    _, _, _, p2 = setup
    sigma = float(dominant_rate(p2.mass, 80.0, p2.k_p))
    a = float((p2.f_air + p2.f_oil) / p2.k_p - p2.delta_p)
    assert float(delta1_first_order(p2, 80.0, 5e-3)) == pytest.approx(
        2 / sigma * np.log(a / (a - 5e-3)), rel=1e-12)
    s2 = float(dominant_rate(p2.mass, 85.0, p2.k_p))
    dd = float(-p2.f_free / p2.k_p)
    assert float(delta2_first_order(p2, 85.0, 9e-3)) == pytest.approx(
        np.log((9e-3 + dd) / dd) / s2, rel=1e-12)
    # near critical damping the first-order return is far shorter than the true one
    assert float(delta2_first_order(p2, 85.0, 9e-3)) < 0.85 * float(
        jax.jit(free_return_exact)(p2, 85.0, 9e-3))


@pytest.fixture(scope="module")
def loop(setup):
    p, d, fr, p2 = setup
    plant = LevelTwoPlant(p2=p2, a_p=p.a_p, air_fraction=fr, variation=Variation(),
                          shape=CurrentShape(), n_samples=N, dt=DT)
    nan = jnp.array([jnp.nan])
    sched = Schedule(lift=jnp.array([5e-3]), opening=nan, closing=nan, per=jnp.asarray(0),
                     open_lift=jnp.float64(9e-3))
    rec = eqx.filter_jit(run_loop, )(plant, p2, IntakeSettings(), sched, jax.random.PRNGKey(0),
                                     d.on_time, 20)
    return {k: np.asarray(v) for k, v in rec.items()}


@pytest.mark.slow
def test_loop_identifies_switches_and_tracks(loop):
    closed = loop["closed"]
    first = int(np.argmax(closed))
    assert 4 <= first < 12  # switched by the convergence detector, in under ten cycles
    assert loop["c_f1"][first - 1] == pytest.approx(80.0, rel=5e-3)
    assert loop["c_f2"][first - 1] == pytest.approx(85.0, rel=1e-2)
    # open loop: the 5 ms lag gives the 9 mm of Table 5.1; closed loop: 5 mm in one cycle
    assert np.all(np.abs(loop["peak"][:first] - 9e-3) < 1e-5)
    assert np.all(np.abs(loop["peak"][first:] - 5e-3) < 1e-5)
    # the feedforward at the measured lift recovers the open-loop lag (Fig. 3.9)
    assert loop["delta1o_measured"][first - 1] == pytest.approx(5e-3, abs=20e-6)


def test_integrator_variance_factors_match_the_closed_forms():
    a = 0.5
    # a window far longer than the correlation: the stationary forms of the module doc
    wo, wc = window_factors(0.0, a, n=20000)
    assert wo == pytest.approx(1.0, abs=1e-12)
    assert wc == pytest.approx(2.0 / (2.0 - a), rel=1e-3)
    rho = 0.95
    co, cc = window_factors(rho, a, n=20000)
    assert co == pytest.approx(1.0, rel=5e-3)
    assert cc == pytest.approx(2.0 / (2.0 - a) * (1 - rho) / (1 - (1 - a) * rho), rel=5e-3)
    # over 200 cycles a slow process shows only part of its variance
    co200, _ = window_factors(rho, a, n=200)
    assert 0.7 < co200 < 0.9


def test_correlated_share_gives_the_reduction_of_an_ideal_integrator():
    """The share derived for a 45 % reduction, simulated through the ideal integrator."""
    rho, a, n = 0.95, 0.5, 200
    share = correlated_share(0.45, rho, a, n)
    co, _ = window_factors(rho, a, n)
    var_slow = share / co  # stationary, for a unit windowed variance
    var_ind = 1.0 - share
    assert predicted_reduction(var_slow, var_ind, rho, a, n) == pytest.approx(0.45, abs=1e-9)
    rng = np.random.default_rng(0)
    runs, burn = 400, 300
    w = rng.standard_normal((runs, burn + n))
    d = np.zeros_like(w)
    d[:, 0] = w[:, 0]
    for k in range(1, burn + n):
        d[:, k] = rho * d[:, k - 1] + np.sqrt(1 - rho**2) * w[:, k]
    y = np.sqrt(var_slow) * d + np.sqrt(var_ind) * rng.standard_normal((runs, burn + n))
    u = np.zeros(runs)
    out = np.empty_like(y)
    for k in range(burn + n):
        out[:, k] = y[:, k] + u
        u = u - a * out[:, k]
    ratio = np.mean(np.var(out[:, burn:], axis=1, ddof=1)) / np.mean(
        np.var(y[:, burn:], axis=1, ddof=1))
    assert 1.0 - np.sqrt(ratio) == pytest.approx(0.45, abs=0.03)


def test_plenum_fluctuation_is_new_every_cycle():
    var = Variation(supply_sigma=jnp.float64(0.0), plenum_sigma=jnp.float64(100.0))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)

    def body(s, k):
        s, supply, *_ = _draws(k, var, s, 4)
        return s, supply

    _, sup = jax.lax.scan(body, initial_noise_state(keys[0], var), keys)
    sup = np.asarray(sup)
    assert np.std(sup) == pytest.approx(100.0, rel=0.05)
    assert abs(np.corrcoef(sup[1:], sup[:-1])[0, 1]) < 0.05


def test_free_return_start_skips_a_stall():
    t = np.arange(2500) * DT
    # top at 9 mm until 28 ms, a 1.5 mm drop, a stall at 7.5 mm until 33 ms, the fall
    y = np.full_like(t, 9e-3)
    y = np.where(t > 28e-3, 9e-3 - 1.5e-3 * np.minimum((t - 28e-3) / 2e-3, 1.0), y)
    fall = np.clip((t - 33e-3) / 3e-3, 0.0, 1.0)
    y = np.where(t > 33e-3, 7.5e-3 * (1 - fall**2), y)
    t4 = 33e-3 + 3e-3 * np.sqrt(0.5)  # y = 3.75 mm
    ts, ys = free_return_start(jnp.asarray(t), jnp.asarray(y), 27e-3, t4)
    assert 32.5e-3 < float(ts) < 33.5e-3
    assert float(ys) == pytest.approx(7.5e-3, abs=0.05e-3)
    # no stall: the end of the top
    y2 = np.where(t > 28e-3, 9e-3 * (1 - np.clip((t - 28e-3) / 4e-3, 0, 1) ** 2), 9e-3)
    ts2, _ = free_return_start(jnp.asarray(t), jnp.asarray(y2), 27e-3, 28e-3 + 4e-3 * 0.7)
    assert 27e-3 <= float(ts2) < 29e-3


def _toy_records(n=6, switch=3):
    """Per-cycle records of a made-up run (the keys of run_loop's record, SI)."""
    keys = ("lag", "t_on1", "t_off1", "reference", "opening_reference", "closing_reference",
            "peak", "measured_peak", "opening", "closing", "lift_integral", "c_f1", "c_f2",
            "rms_open", "rms_close", "dt1_detected", "dt2_detected", "delta1o_next",
            "delta1o_measured", "delta1o_first_order", "delta2o_next", "delta2o_measured",
            "delta2o_first_order", "delta2_measured")
    rec = {k: np.linspace(1e-3, 2e-3, n) for k in keys}
    rec["opening_reference"] = np.full(n, np.nan)
    rec["closing_reference"] = np.full(n, np.nan)
    rec["reference"] = np.full(n, 9e-3)
    rec["closed"] = np.arange(n) >= switch - 1
    rec["ok"] = np.ones(n, bool)
    return rec


def test_plot_run_returns_the_figure_and_draws_into_a_given_one():
    from matplotlib.figure import Figure

    meta = dict(plant="level_two", rpm=1200.0, operating_point=dict(supply_psi=80.0))
    res = summarize(_toy_records(), meta)
    assert res["switch_cycle"] == 3
    fig = plot_run(res)
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    mine = Figure()
    assert plot_run(res, fig=mine) is mine and len(mine.axes) == 3


def _lift_loop_on_a_linear_plant(p2, settings, y_ref, g_true, lag_star, n):
    """The closed-loop lift command of :func:`lift_command` run ``n`` cycles against a
    linear stand-in plant ``y = y_ref + g_true (lag - lag_star)`` (the feedforward at the
    reference, ``dt1 = dt2``): the measured peaks, m."""
    from types import SimpleNamespace

    from epvajax.intake._loop import initial_controller, lift_command

    w_ff = delta1_exact(p2, p2.c_f1, y_ref)
    ff1 = lambda y: w_ff  # noqa: E731 (the reference is constant)
    ref = SimpleNamespace(lift=y_ref)
    st0 = eqx.tree_at(lambda s: s.closed, initial_controller(settings, p2, 20e-3),
                      jnp.asarray(True))

    def body(carry, _):
        i_lift, lag = carry
        y = y_ref + g_true * (lag - lag_star)
        st = eqx.tree_at(lambda s: s.i_lift, st0, i_lift)
        det = SimpleNamespace(pts=SimpleNamespace(y_peak=y))
        i_new, lag_new = lift_command(settings, st, p2, ff1, ref, ref, det, w_ff,
                                      jnp.asarray(True), 0.0)
        return (i_new, lag_new), y

    _, ys = jax.lax.scan(body, (jnp.float64(0.0), w_ff), None, length=n)
    return ys


def test_lift_gain_floor_stops_the_period_two_cycle_above_the_model_peak(setup):
    """A reference above the model's largest peak: the feedforward gives the rise time and
    the model's sensitivity there is 0; the plant (as sensitive as the model at its most
    sensitive lift) needs 0.5 ms more. With the floor at 1/3 the PI's pole is 1 - 0.5 x 3 =
    -1/2 (the error halves and alternates), at 1/2 it is 0 (one cycle); a floor far below the
    plant's sensitivity (0.1 m/s against ~2.6 m/s here) gives a pole far below -1,
    a period-2 limit cycle held by the anti-windup clamp."""
    _, _, _, p2 = setup
    q = eqx.tree_at(lambda q: q.c_f1, p2, jnp.float64(30.0))  # under-damped: saturates

    @jax.jit
    def errors():
        t_rise = rise_time(q, q.c_f1)
        y_ref = 1.05 * peak_after_pulse(q, t_rise)[0]
        g_top = jax.jvp(lambda w: peak_after_pulse(q, w)[0], (t_rise,), (1.0,))[1]
        g_true = largest_lift_gain(q)

        def one(x):
            s = IntakeSettings(lift_gain_floor=x)
            return y_ref - _lift_loop_on_a_linear_plant(q, s, y_ref, g_true, t_rise + 0.5e-3, 16)

        floors = jnp.stack([jnp.float64(1.0 / 3.0), jnp.float64(0.5), 0.1 / g_true])
        return jax.vmap(one)(floors), g_top, g_true

    e, g_top, g_true = errors()
    e = np.asarray(e)
    assert abs(float(g_top)) < 1e-9  # the model's g at its largest peak
    e0 = float(g_true) * 0.5e-3  # the first cycle's error, m
    np.testing.assert_allclose(e[0], e0 * (-0.5) ** np.arange(16), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(e[1][1:], 0.0, atol=1e-12)
    assert IntakeSettings().lift_gain_floor == pytest.approx(1.0 / 3.0)
    tail = e[2][-6:]
    assert np.all(tail[:-1] * tail[1:] < 0) and np.min(np.abs(tail)) > 1e-3  # period two
    np.testing.assert_allclose(tail[2:], tail[:-2], rtol=1e-6)


def test_floored_feedforward_continues_the_model_past_its_saturation(setup):
    """Up to the lift where the model's sensitivity falls to the floor the feedforward is the
    exact inverse; above it the straight line of the floored slope, so a reference above the
    model's largest peak gets a finite width that grows with the reference (not the rise
    time), and the model's sensitivity at the saturation point is the floor."""
    _, _, _, p2 = setup
    q = eqx.tree_at(lambda q: q.c_f1, p2, jnp.float64(30.0))

    @jax.jit
    def case():
        pt = saturation_point(q, 1.0 / 3.0)
        y_top = peak_after_pulse(q, rise_time(q, q.c_f1))[0]
        ys = jnp.stack([0.5 * pt[1], pt[1], pt[1] + 1e-4, y_top, 1.1 * y_top])
        ws = jax.vmap(lambda y: delta1_floored(q, q.c_f1, y, pt))(ys)
        return (pt, ys, ws, peak_after_pulse(q, ws[0])[0], lift_gain(q, pt[0]),
                largest_lift_gain(q), y_top)

    (w_c, y_c, g_f), ys, ws, y_0, g_c, g_max, y_top = case()
    assert float(g_f) == pytest.approx(float(g_max) / 3.0, rel=1e-12)
    assert float(g_c) == pytest.approx(float(g_f), rel=0.03)  # interpolated on the grid
    assert 0.9 * float(y_top) < float(y_c) < float(y_top)
    assert float(y_0) == pytest.approx(float(ys[0]), rel=1e-9)  # the exact inverse below
    assert float(ws[1]) == pytest.approx(float(w_c), rel=1e-9)  # continuous at y_c
    np.testing.assert_allclose(np.diff(np.asarray(ws[1:])) / np.diff(np.asarray(ys[1:])),
                               1.0 / float(g_f), rtol=1e-9)
    assert float(ws[4]) > float(ws[3]) > float(w_c)


@pytest.mark.slow
@pytest.mark.parametrize("wrt", ["c_f1", "lift_gain_floor"])
def test_floored_feedforward_derivative_matches_differences(setup, wrt):
    """Above the model's largest peak the floored width's forward derivative in C_f1 and in
    the sensitivity floor agrees with central differences, though the saturation width w_c
    is held in derivatives: the width depends on w_c only through ``1 - g(w_c) / g_f``,
    which is zero where the grid's interpolation puts w_c."""
    _, _, _, p2 = setup
    q = eqx.tree_at(lambda q: q.c_f1, p2, jnp.float64(30.0))
    y = 1.1 * float(peak_after_pulse(q, rise_time(q, q.c_f1))[0])

    def width(x):
        c, floor = (x, 1.0 / 3.0) if wrt == "c_f1" else (jnp.float64(30.0), x)
        qc = eqx.tree_at(lambda q: q.c_f1, q, c)
        return delta1_floored(qc, c, y, saturation_point(qc, floor))

    x, h = (jnp.float64(30.0), 1e-3) if wrt == "c_f1" else (jnp.float64(1.0 / 3.0), 1e-5)
    d_fwd, d_fd = jax.jit(lambda: (jax.jvp(width, (x,), (1.0,))[1],
                                   (width(x + h) - width(x - h)) / (2 * h)))()
    assert abs(float(d_fwd)) > 0
    assert float(d_fwd) == pytest.approx(float(d_fd), rel=1e-3)


def test_initial_controller_state_is_not_weakly_typed(setup):
    """The cycle scan's initial carry has the dtypes the update returns, none weakly typed:
    a weakly typed carry makes ``lax.scan`` trace the whole cycle (plant and controller)
    twice, to promote it."""
    from epvajax.intake._loop import initial_controller

    _, _, _, p2 = setup
    state = initial_controller(IntakeSettings(), p2, 20e-3)
    weak = [jax.tree_util.keystr(path) for path, leaf in
            jax.tree_util.tree_flatten_with_path(state)[0] if leaf.weak_type]
    assert weak == []

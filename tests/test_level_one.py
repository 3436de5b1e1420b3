"""The level-one model: balances, consistency, calibration targets, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as e
from epvajax.level_one._thesis import CH2_REPORTED
from epvajax.level_one._flow import mass_flow
from epvajax.level_one._model import M_IN, M_P, P_L, P_P, W, Y, Z, commands
from epvajax.level_one._simulate import _edges, _simulate_drive, _solve

P = e.default_params()
OP = e.OperatingPoint(30.0, 100.0, 0.30, 5.0)


@pytest.fixture(scope="module")
def trace():
    return e.simulate(P, OP)


def test_trace_shapes_and_grid(trace):
    n = 2500  # 100 ms on the bench's 40 us grid
    assert trace.lift.shape == (n,)
    np.testing.assert_allclose(np.diff(np.asarray(trace.t)), 40e-6, rtol=1e-9)
    assert int(trace.result) == 0
    assert np.all(np.isfinite(np.asarray(trace.lift)))


def test_simulate_with_steps_is_simulate_with_the_step_count(trace):
    drive = OP.drive()
    tr, y_end, steps = e.level_one.simulate_with_steps(
        P, drive, e.rest_state(P, drive), 1, trace.lift.shape[0]
    )
    np.testing.assert_array_equal(np.asarray(tr.lift), np.asarray(trace.lift))
    assert y_end.shape == (e.N_STATES,)
    assert 0 < int(steps) < e.level_one.MAX_STEPS


def _full_states(params, op, ts):
    drive = op.drive()
    y0 = e.rest_state(params, drive)
    ys, _, res, _ = _solve(
        params, drive, y0, 0.0, float(drive.period), ts, _edges(drive, 1), None, 1e-9, 1e-9,
        200000,
    )
    assert int(res) == 0
    return drive, ys


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_chamber_mass_balance():
    """Integrated net mass flow into the chamber equals its change of mass (Eq. 2.21)."""
    ts = jnp.linspace(0.0, 0.025, 12501)  # 2 us steps over the opening and dwell
    drive, ys = _full_states(P, OP, ts)
    p = P

    def net_flow(y):
        v_p = p.v_dead_p + p.a_p * y[Y]
        t_p = y[P_P] * v_p / (y[M_P] * p.gas_r)
        v_l = p.v_dead_l + jnp.pi * p.r2**2 * y[Z]
        t_l = y[P_L] * v_l / (y[13] * p.gas_r)
        face = jnp.pi * p.r1**2
        a_in = jnp.minimum(2 * jnp.pi * p.r1 * jnp.maximum(y[W], 0.0), face)
        a_out = jnp.minimum(2 * jnp.pi * p.r1 * jnp.maximum(y[Z], 0.0), face)
        mi, _ = mass_flow(p.cd_in * a_in, drive.supply, p.t_atm, y[P_P], t_p, p.gas_k, p.gas_r)
        cd = jnp.where(y[P_P] >= y[P_L], p.cd_out, p.cd_in_l)
        mo, _ = mass_flow(cd * a_out, y[P_P], t_p, y[P_L], t_l, p.gas_k, p.gas_r)
        return mi - mo, mi

    net, inflow = jax.vmap(net_flow)(ys)
    dt = float(ts[1] - ts[0])
    integral = float(jnp.sum(0.5 * (net[1:] + net[:-1])) * dt)
    change = float(ys[-1, M_P] - ys[0, M_P])
    assert change > 1e-6  # the chamber really filled
    assert integral == pytest.approx(change, rel=2e-3)
    drawn = float(jnp.sum(0.5 * (inflow[1:] + inflow[:-1])) * dt)
    assert drawn == pytest.approx(float(ys[-1, M_IN]), rel=2e-3)


def test_ideal_gas_temperature_physical(trace):
    drive, ys = _full_states(P, OP, jnp.linspace(0.0, 0.1, 501))
    v_p = P.v_dead_p + P.a_p * ys[:, Y]
    temp = ys[:, P_P] * v_p / (ys[:, M_P] * P.gas_r)
    assert float(jnp.min(temp)) > 150.0 and float(jnp.max(temp)) < 500.0


@pytest.fixture(scope="module")
def matrix():
    ops = e.thesis_matrix()
    tr = e.simulate_matrix(P, ops)
    return ops, tr, e.metrics.trace_metrics(tr)


def test_matrix_equals_point_by_point(matrix):
    ops, mat, _ = matrix
    assert mat.lift.shape == (18, 2500)
    for k in (1, 10, 17):  # a 100 ms, a 40 ms and a 24 ms point
        # the same batched solver on one point: XLA fuses the batched and single programs
        # differently, so accept/reject decisions can flip: equal to well within tolerance
        one = e.simulate(P, ops[k], adjoint="forward")
        n = one.lift.shape[0]
        np.testing.assert_allclose(np.asarray(mat.lift[k, :n]), np.asarray(one.lift), atol=1e-6)
        assert np.all(np.isnan(np.asarray(mat.lift[k, n:])))
        # diffrax's Tsit5 (the reverse-mode path): the same method, its own step sequence,
        # so equal to within the tolerance (1e-6 on the scaled state: ~1 um of lift)
        ref = e.simulate(P, ops[k])
        np.testing.assert_allclose(np.asarray(mat.lift[k, :n]), np.asarray(ref.lift), atol=1e-6)


def test_second_call_does_not_recompile():
    before = _simulate_drive._cache_size()
    e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.6), OP)
    e.simulate(e.replace_params(P, c_f=71.0, alpha_p=0.8), OP)
    assert _simulate_drive._cache_size() - before <= 1


def test_commands_timing():
    d = OP.drive()
    for t, c1, c2 in [(0.0, 1, 0), (0.004, 1, 0), (0.005, 1, 1), (0.0299, 1, 1), (0.0301, 0, 1),
                      (0.0349, 0, 1), (0.0351, 0, 0), (0.1, 1, 0)]:  # fmt: skip
        a, b = commands(t, d)
        assert (float(a), float(b)) == (c1, c2), t


# ---- calibration targets of Sec. 2.4.2 (lift within 10 %, rise time within 1 ms)
TARGETS_30 = {(k[1], k[3]): v for k, v in CH2_REPORTED.items() if k[0] == 30.0}


def test_thesis_matrix_points():
    ops = e.thesis_matrix()
    assert len(ops) == 18
    assert sum(op.supply_psi == 30 for op in ops) == 6
    assert {(op.duty, op.lag_ms) for op in ops if op.supply_psi == 40} == {
        (0.3, 3.0), (0.3, 5.0), (0.25, 3.0), (0.25, 5.0)}  # fmt: skip


def test_calibration_30_psi(matrix):
    ops, tr, m = matrix
    for k, op in enumerate(ops):
        if op.supply_psi != 30:
            continue
        peak_t, rise_t = TARGETS_30[(op.period_ms, op.lag_ms)]
        assert float(m.peak_lift[k]) * 1e3 == pytest.approx(peak_t, rel=0.10), op
        assert abs(float(m.rise_time[k]) * 1e3 - rise_t) <= 1.0, op


def test_calibration_40_psi(matrix):
    ops, tr, m = matrix
    for k, op in enumerate(ops):
        if op.supply_psi != 40:
            continue
        rise = float(m.rise_time[k]) * 1e3
        assert 3.0 <= rise <= 7.0, op  # "4 to 6 ms", within 1 ms
        if op.period_ms == 24.0:
            continue  # reported beside the targets, not a target
        target = 8.0 if op.lag_ms == 5.0 else 6.0
        assert float(m.peak_lift[k]) * 1e3 == pytest.approx(target, rel=0.10), op


def test_lag_and_pressure_order_lift(matrix):
    ops, tr, m = matrix
    peak = {
        (o.supply_psi, o.period_ms, o.duty, o.lag_ms): float(x) for o, x in zip(ops, m.peak_lift)
    }
    assert peak[(30, 100, 0.3, 5)] > peak[(30, 100, 0.3, 3)] + 1e-3
    assert peak[(40, 100, 0.3, 5)] > peak[(30, 100, 0.3, 5)] + 1e-3
    # 24 ms: solenoid 1 is released before full expansion, the 5 ms lift is cut
    assert peak[(30, 24, 0.3, 5)] < peak[(30, 100, 0.3, 5)] - 0.05e-3


def test_seating_velocity_below_half_metre_per_second(matrix):
    ops, tr, m = matrix
    v = np.asarray(m.seating_velocity)
    assert np.all(np.isfinite(v)) and np.all(v < 0.5)


def test_dwell_swing_and_damped_return(trace):
    t = np.asarray(trace.t)
    y = np.asarray(trace.lift)
    v = np.asarray(trace.velocity)
    m = e.metrics.trace_metrics(trace)
    dwell = (t > float(m.first_peak_time)) & (t < 0.030)  # until solenoid 1 is released
    sign_changes = np.sum(np.diff(np.sign(v[dwell])) != 0)
    assert sign_changes >= 4  # an oscillation on top of the profile...
    early = np.ptp(y[dwell][:50])
    late = np.ptp(y[dwell][-50:])
    assert late < 0.2 * early  # ...that damps out
    ret = (t > 0.030) & (y > 0)
    vmax = np.max(-v[ret])
    near_seat = ret & (y < 0.3e-3)
    assert vmax > 1.0 and np.max(-v[near_seat]) < 0.3 * vmax  # the damper slows the return


def test_24ms_has_no_dwell(matrix):
    ops, tr, m = matrix
    k = next(i for i, o in enumerate(ops) if (o.supply_psi, o.period_ms, o.lag_ms) == (30, 24, 5))
    v = np.asarray(tr.velocity[k])
    t = np.asarray(tr.t[k])
    after = (t > float(m.first_peak_time[k])) & (t < float(m.closing_time[k]))
    assert np.all(v[after] < 0.05)  # straight from the peak into the return


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(supply_psi=-5, period_ms=100, duty=0.3, lag_ms=5), "supply_psi"),
        (dict(supply_psi=30, period_ms=0, duty=0.3, lag_ms=5), "period_ms"),
        (dict(supply_psi=30, period_ms=100, duty=1.2, lag_ms=5), "duty"),
        (dict(supply_psi=30, period_ms=100, duty=30, lag_ms=5), "duty"),
        (dict(supply_psi=30, period_ms=100, duty=0.3, lag_ms=-1), "lag_ms"),
        (dict(supply_psi=30, period_ms=100, duty=0.3, lag_ms=30), "lag_ms"),
        (dict(supply_psi=30, period_ms=100, duty=0.6, lag_ms=50), "lag_ms"),
        (dict(supply_psi=float("nan"), period_ms=100, duty=0.3, lag_ms=5), "supply_psi"),
        (dict(supply_psi=30, period_ms=100, duty=0.3, lag_ms=5, oil_psi=-1), "oil_psi"),
        (dict(supply_psi="abc", period_ms=100, duty=0.3, lag_ms=5), "supply_psi"),
    ],
)
def test_bad_operating_points(kwargs, field):
    with pytest.raises(ValueError) as err:
        e.OperatingPoint(**kwargs)
    msg = str(err.value)
    assert field in msg and "\n" not in msg


def test_unknown_parameter_lists_valid_names():
    with pytest.raises(ValueError, match="valid names: .*c_f"):
        e.replace_params(P, c_ff=1.0)
    with pytest.raises(ValueError, match="unknown preset"):
        e.default_params("nope")
    assert float(e.get_param(e.replace_params(P, c_f=12.5), "c_f")) == 12.5


def test_every_parameter_documented():
    """Every parameter has a unit, a description, a source and a range; every preset value
    lies inside its range and every relation holds (tests/test_param_ranges.py checks the
    ranges themselves)."""
    for name in e.PARAM_NAMES:
        unit, desc, source, rng = e.PARAM_INFO[name]
        assert unit and desc and source, name
        assert isinstance(rng, e.ParamRange) and rng.low < rng.high, name
    for preset in e.PRESETS:
        p = e.default_params(preset)
        for n in e.PARAM_NAMES:
            assert e.PARAM_INFO[n].range.contains(float(getattr(p, n))), (preset, n)
        for rel in e.PARAM_RELATIONS:
            vals = {k: float(getattr(p, k)) for k in (rel.name, *rel.needs)}
            assert rel.holds(vals), (preset, rel.text)


# ---- bench preset (the 3-valve head of chapters 3-5): Tables 5.1-5.3
BENCH_OPS = [e.OperatingPoint(80, 100, 0.25, 5, 90), e.OperatingPoint(80, 24, 0.25, 5, 90),
             e.OperatingPoint(80, 100, 0.25, 3.4, 90)]  # fmt: skip


@pytest.fixture(scope="module")
def bench():
    tr = e.simulate_matrix(e.default_params("bench"), BENCH_OPS)
    return tr, e.metrics.trace_metrics(tr)


def test_bench_preset_tables_5_1_to_5_3(bench):
    """80 psi air, 90 psi oil, 25 % duty: the peak lift inside the range of the five group
    means of each table, and within 10 % of "about 9 mm" / "about 3.2 mm"."""
    tr, m = bench
    assert np.all(np.asarray(tr.result) == 0)
    peak = np.asarray(m.peak_lift) * 1e3
    assert 8.83 <= peak[0] <= 9.69  # Table 5.1: 1200 rpm, 5 ms lag, means 8.83-9.69 mm
    assert peak[0] == pytest.approx(9.0, rel=0.10)
    assert 8.59 <= peak[1] <= 9.14  # Table 5.2: 5000 rpm, 5 ms lag, means 8.59-9.14 mm
    assert 2.68 <= peak[2] <= 3.51  # Table 5.3: 1200 rpm, 3.4 ms lag, means 2.68-3.51 mm
    assert peak[2] == pytest.approx(3.2, rel=0.10)
    assert np.all(np.asarray(m.seating_velocity) < 0.5)


def test_bench_delays_and_damper(bench):
    """Delta t_1 > Delta t_2 (Sec. 3.3.1) from the cups' blow-down, and a working damper."""
    tr, m = bench
    t = np.asarray(tr.t[0])
    w = np.asarray(tr.inlet_valve[0])
    i_open = int(np.argmax(w > 0.05e-3))
    i_shut = i_open + int(np.argmax(w[i_open:] < 0.05e-3))
    dt1, dt2 = t[i_open], t[i_shut] - 5e-3
    assert dt1 > dt2 + 1e-3  # the inlet valve waits for its cup to vent, closes on a refill
    assert 2e-3 < dt2 < dt1 < 6e-3  # inside the 6 ms on-time of Table 5.2
    y, v = np.asarray(tr.lift[0]), np.asarray(tr.velocity[0])
    ret = (t > 0.025) & (y > 0)
    near_seat = ret & (y < 0.3e-3)
    assert np.max(-v[near_seat]) < 0.3 * np.max(-v[ret])  # the damper slows the return


def test_cups_instantaneous_without_volume():
    """cup_volume = 0 (chapter2): the cup states do not move and the cups follow the
    spools (Sec. 2.2); cup_volume > 0 (bench): the cup pressures are the states."""
    from epvajax.level_one._model import P_CL, P_CR, X1, observe

    d = OP.drive()
    y = e.rest_state(P, d).at[X1].set(0.5 * float(P.spool_travel))
    dy = e.level_one_derivatives(0.001, y, P, d)
    assert float(dy[P_CR]) == 0.0 and float(dy[P_CL]) == 0.0
    obs = observe(0.001, y, P, d)
    assert float(obs["p_cup_r"]) == pytest.approx(float(d.supply - 0.5 * (d.supply - P.p_atm)))
    pb = e.default_params("bench")
    yb = e.rest_state(pb, d).at[X1].set(float(pb.spool_travel))
    dyb = e.level_one_derivatives(0.001, yb, pb, d)
    assert float(dyb[P_CR]) < -1e6  # spool 1 open: the inlet cup blows down (Pa/s)
    assert float(dyb[P_CL]) > 1e6  # and the outlet cup fills
    assert float(observe(0.001, yb, pb, d)["p_cup_r"]) == float(d.supply)


def test_step_budget_follows_the_tolerance():
    lo = e.level_one
    assert lo.step_budget(1) == lo.MAX_STEPS and lo.step_budget(3) == 3 * lo.MAX_STEPS
    assert lo.step_budget(1, 1e-11, 1e-11) == 10 * lo.MAX_STEPS  # (1e-6 / 1e-11) ** (1/5)
    assert lo.step_budget(2, 1e-4, 1e-4) == 2 * lo.MAX_STEPS  # never below the default
    assert lo.step_budget(1, 1e-6, 1e-8) == lo.step_budget(1, 1e-8, 1e-8)  # the tighter


@pytest.mark.slow
def test_tight_tolerance_solve_ends_with_the_default_budget():
    """At rtol = atol = 1e-11 a 100 ms cycle needs more than MAX_STEPS steps: with the
    default budget it finishes (finite trace, result 0), with MAX_STEPS it reports the
    exhausted budget in ``result`` instead of raising."""
    tight = e.simulate(P, OP, rtol=1e-11, atol=1e-11)
    assert int(tight.result) == 0 and np.all(np.isfinite(np.asarray(tight.lift)))
    short = e.simulate(P, OP, rtol=1e-11, atol=1e-11, max_steps=e.level_one.MAX_STEPS)
    assert int(short.result) != 0
    with pytest.raises(e.EpvaError):
        e.check_trace(short, "tight")
    ref = e.simulate(P, OP)  # the default tolerance agrees to its own accuracy
    assert np.max(np.abs(np.asarray(tight.lift) - np.asarray(ref.lift))) < 20e-6

"""The piecewise ICP across the segment breaks, and the level-one exhaust plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import epvajax as ep
from epvajax.units import MM, MS, P_ATM, PSI
from epvajax.exhaust import SegmentModel
from epvajax.exhaust import _plant_l1 as l1
from epvajax.exhaust._cylinder import chamber_gas
from epvajax.exhaust._piecewise import icp
from epvajax.exhaust._settings import default_settings, replace_settings


def _model():
    return SegmentModel(
        mass=jnp.asarray(0.1), c_f=jnp.asarray(74.0), k_p=jnp.asarray(16195.0),
        delta_p=jnp.asarray(4.7e-3), f_air=jnp.asarray(690.0), f_oil=jnp.asarray(65.0),
        p=jnp.array([-60000.0, -15000.0, -5000.0]), q=jnp.array([400.0, 310.0, 230.0]),
        breaks=jnp.array([2e-3, 8e-3]),
    )  # fmt: skip


def test_icp_follows_the_piecewise_model_across_the_breaks():
    m = _model()
    rng = np.random.default_rng(3)
    x0 = rng.uniform(0.0, 10e-3, 16)
    v0 = rng.uniform(0.0, 4.0, 16)
    xe, ve = jax.jit(lambda a, b: icp(m, a, b, 2e-3))(jnp.asarray(x0), jnp.asarray(v0))

    pp, qq, br = np.asarray(m.p), np.asarray(m.q), np.asarray(m.breaks)
    mass, cf, kp = float(m.mass), float(m.c_f), float(m.k_p)
    f0 = float(m.f_air + m.f_oil - m.k_p * m.delta_p)

    def rhs(_, s):
        j = int(s[0] > br[0]) + int(s[0] > br[1])
        return [s[1], (f0 - qq[j] - cf * s[1] - (kp + pp[j]) * s[0]) / mass]

    crossed = 0
    for i in range(x0.size):
        sol = solve_ivp(rhs, (0, 2e-3), [x0[i], v0[i]], method="DOP853", rtol=1e-11,
                        atol=[1e-13, 1e-10], max_step=1e-5)  # fmt: skip
        assert abs(float(xe[i]) - sol.y[0, -1]) < 1e-8
        assert abs(float(ve[i]) - sol.y[1, -1]) < 2e-5
        crossed += int(np.searchsorted(br, x0[i]) != np.searchsorted(br, sol.y[0, -1]))
    assert crossed >= 5  # the draw exercises the break crossings
    # the earlier 4-substep scheme is off by far more on the same states
    x4, v4 = icp(m, jnp.asarray(x0), jnp.asarray(v0), 2e-3, 4)
    assert np.max(np.abs(np.asarray(v4) - np.asarray(ve))) > 10 * 2e-5


@pytest.mark.slow
def test_level_one_plant_sample_by_sample_matches_one_solve():
    """Per-sample solves with the commands held (the closed loop's scheme) against
    epvajax.simulate's one solve with the edges as jump times, without back pressure
    (a chamber at ambient pressure: F_b = 0, no flow)."""
    p = ep.default_params("exhaust")
    s = replace_settings(default_settings(), chamber_supply=0.0)
    lag, on, n = 4.0 * MS, 50 * MS, 300  # 12 ms
    sup = jnp.asarray(P_ATM + 120 * PSI)
    d = ep.Drive(supply=sup, oil=sup, period=jnp.asarray(0.2), on_time=jnp.asarray(on),
                 lag=jnp.asarray(lag))  # fmt: skip
    gas = chamber_gas(p, s, jnp.asarray(1.0))
    m0 = P_ATM * s.chamber_volume / (p.gas_r * s.chamber_temp)
    dt = float(s.dt)

    @jax.jit
    def run():
        def body(st, k):
            t = k * dt
            c2 = t >= lag - 1e-9
            st2 = l1.step("chamber", st, t, dt, 1.0, c2, p, d, gas, s)
            x, _ = l1.lift(st)
            return st2, (x, l1.pressure("chamber", t, st, gas, p, s), st.fail)

        return jax.lax.scan(body, l1.initial_state(p, d, m0), jnp.arange(n))[1]

    x, pg, fail = run()
    ref = ep.simulate(p, d, dt=dt)
    xr = np.asarray(ref.lift[:n])
    assert not np.any(np.asarray(fail))
    assert np.max(xr) > 3 * MM  # the valve opens in this span
    assert np.max(np.abs(np.asarray(x) - xr)) < 0.01 * MM
    assert np.max(np.abs(np.asarray(pg) - P_ATM)) < 1.0  # no back pressure


@pytest.mark.check
def test_level_one_closed_loop_runs_and_reports():
    from epvajax.exhaust import control_exhaust

    res, out = control_exhaust(reference_mm=[14.0], cycles_per_step=3, plant="level_one",
                               back_pressure="chamber", seed=1)  # fmt: skip
    assert res["summary"]["solver_failures"] == 0
    pk = np.array([c["peak_lift_mm"] for c in res["cycles"]])
    assert np.all(np.isfinite(pk)) and np.all(pk > 5.0)
    assert res["kalman"]["max_abs_error_mm"] < 0.3
    # solenoid 2 fired by the prediction (after dt1, before the lag_max fallback of 9 ms),
    # not at the first sample: the identified model (identify_level_one) knows 14 mm needs
    # a lag beyond the ~2.2 ms dt1 (the equivalent-rectangle model fired at dt1)
    assert res["summary"]["fired_by_prediction"] == 3
    lag = np.asarray(out.lag)
    assert np.all(lag > 3.0 * MS) and np.all(lag < 9.0 * MS)


def test_sampled_icp_and_pdc_match_the_closed_forms():
    """The loop's one-sample transitions against the exact piecewise ICP and PDC."""
    from epvajax.exhaust._piecewise import icp_sampled, pdc, pdc_sampled, transitions

    m = _model()
    tr = transitions(m, 40e-6)
    rng = np.random.default_rng(5)
    x0 = jnp.asarray(rng.uniform(0.0, 10e-3, 64))
    v0 = jnp.asarray(rng.uniform(0.0, 4.0, 64))
    xe, ve = icp(m, x0, v0, 2e-3)
    xs, vs = icp_sampled(tr, m, x0, v0, 50)
    assert np.max(np.abs(np.asarray(xs - xe))) < 10e-6
    assert np.max(np.abs(np.asarray(vs - ve))) < 5e-3
    pe, _ = pdc(m, xe, ve)
    ps = pdc_sampled(tr, m, xe, ve, 250)
    assert np.all(np.isfinite(np.asarray(pe))) and np.all(np.isfinite(np.asarray(ps)))
    assert np.max(np.abs(np.asarray(ps - pe))) < 2e-6
    # not moving up: the peak is where it is; a valve that does not stop in time: +inf
    assert float(pdc_sampled(tr, m, 3e-3, -0.5, 250)) == 3e-3
    assert np.isinf(float(pdc_sampled(tr, m, 3e-3, 4.0, 2)))


def test_pressure_affine_fit_recovers_known_coefficients():
    from epvajax.exhaust._piecewise import fit_segments_pressure

    rng = np.random.default_rng(2)
    x = rng.uniform(0.0, 12e-3, 3000)
    d = rng.uniform(-0.25, 0.25, 3000)
    m0, m1 = _model(), _model()
    m1 = SegmentModel(**{**{f: getattr(m0, f) for f in m0.__dataclass_fields__},
                         "p": jnp.array([-20000.0, 5000.0, -1000.0]),
                         "q": jnp.array([100.0, 60.0, 80.0])})  # fmt: skip
    # m1 must be continuous at the breaks, as the fit is: adjust its intercepts
    b = np.asarray(m0.breaks)
    p1 = np.asarray(m1.p)
    q1 = np.array([100.0, 0.0, 0.0])
    q1[1] = q1[0] + (p1[0] - p1[1]) * b[0]
    q1[2] = q1[1] + (p1[1] - p1[2]) * b[1]
    f0 = np.asarray(jax.vmap(m0.force_fit)(jnp.asarray(x)))
    j = np.searchsorted(b, x)
    f = f0 + d * (p1[j] * x + q1[j]) + rng.normal(0.0, 0.5, x.size)
    p, q, pp, qq = fit_segments_pressure(x, f, d)
    assert np.allclose(np.asarray(p), np.asarray(m0.p), rtol=0, atol=400.0)
    assert np.allclose(np.asarray(q), np.asarray(m0.q), rtol=0, atol=1.0)
    assert np.allclose(np.asarray(pp), p1, rtol=0, atol=2000.0)
    assert np.allclose(np.asarray(qq), q1, rtol=0, atol=5.0)


@pytest.mark.slow
def test_exhaust_level_one_calibration_pins_fig_4_19():
    """The exhaust preset's level-one actuator (experiments/calibrate_exhaust_level_one.py):
    open loop at 120 psi supply and a 60 psi chamber, the lags for 6/8/10 mm within 0.4 ms
    of Fig 4.19's 3.8/4.1/4.8 ms (calibrated: 3.49/4.21/4.97), rising with the lift, and the
    solenoid-to-inlet-port-valve delays within Sec. 5's 2 ms (calibrated 2.00 / 1.46 ms).
    Before this calibration (the bench actuator: 1 cm^3 cups, 12 V driver) 6 mm came at
    a 5.0 ms lag and nothing below 3.5 ms opened the valve, which this test fails."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "experiments" / "calibrate_exhaust_level_one.py"
    spec = importlib.util.spec_from_file_location("cal_ex_l1", path)
    cal = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cal)
    s, drive = cal.setup()
    run = cal.batch(s, drive)
    tab = cal.lag_table(ep.default_params("exhaust"), run, np.arange(2.5, 6.01, 0.25))
    lags = np.asarray(tab["lag_for_6_8_10_ms"])
    assert np.all(np.isfinite(lags)) and np.all(np.diff(lags) > 0)
    np.testing.assert_allclose(lags, [3.8, 4.1, 4.8], atol=0.4)
    assert tab["inlet_open_delay_ms"] < 2.05 and tab["inlet_shut_delay_ms"] < 2.0
    assert tab["inlet_open_delay_ms"] > tab["inlet_shut_delay_ms"]  # Delta t_1 > Delta t_2

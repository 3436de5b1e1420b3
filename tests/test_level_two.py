"""Level-two model: closed-form stages against diffrax, the three cases, gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import epvajax as ej
from epvajax.level_two import (
    air_fraction_for_lift,
    cycle_trace,
    dominant_rate,
    level_two_cycle,
    level_two_params,
    lock_equilibrium,
    lock_force,
    stage_state,
    time_to_peak,
)
from epvajax.level_two._integrate import integrate_level_two

M, K = 0.1, 20000.0
C_CRIT = 2.0 * np.sqrt(K * M)


def _numeric_stage(c, f, y0, v0, ts):
    """Independent reference: SciPy's DOP853 on the same linear ODE."""

    def vf(t, s):
        return [s[1], (f - c * s[1] - K * s[0]) / M]

    sol = solve_ivp(vf, (0.0, float(ts[-1])), [y0, v0], method="DOP853", t_eval=np.asarray(ts),
                    rtol=1e-12, atol=1e-15)
    return sol.y[0], sol.y[1]


_stage = jax.jit(stage_state)
_peak_time = jax.jit(time_to_peak)


@pytest.mark.parametrize("c", [0.5 * C_CRIT, C_CRIT, C_CRIT * (1 + 1e-7), 2.0 * C_CRIT])
def test_stage_closed_form_matches_ode(c):
    ts = jnp.linspace(0.0, 0.02, 41)
    y, v = _stage(M, c, K, 250.0, 0.003, 1.2, ts)
    yn, vn = _numeric_stage(c, 250.0, 0.003, 1.2, ts)
    np.testing.assert_allclose(y, yn, atol=1e-10)
    np.testing.assert_allclose(v, vn, atol=1e-8)


@pytest.mark.parametrize("c", [0.6 * C_CRIT, C_CRIT, 1.8 * C_CRIT])
def test_time_to_peak_is_velocity_zero(c):
    t = _peak_time(M, c, K, -60.0, 0.006, 2.0)
    _, v = _stage(M, c, K, -60.0, 0.006, 2.0, t)
    _, v_before = _stage(M, c, K, -60.0, 0.006, 2.0, 0.99 * t)
    assert abs(float(v)) < 1e-9
    assert float(v_before) > 0


def test_dominant_rate_three_cases():
    assert float(dominant_rate(M, 60.0, K)) == pytest.approx(60.0 / (2 * M))
    assert float(dominant_rate(M, C_CRIT, K)) == pytest.approx(np.sqrt(K / M))
    c = 150.0
    slow = abs((-c + np.sqrt(c * c - 4 * K * M)) / (2 * M))
    assert float(dominant_rate(M, c, K)) == pytest.approx(slow)
    # gradient is finite at critical damping (double where)
    g = jax.grad(lambda cc: dominant_rate(M, cc, K))(C_CRIT)
    assert np.isfinite(float(g))


@pytest.fixture(scope="module")
def plant():
    p = ej.default_params("bench")
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    fr = air_fraction_for_lift(p, d, 9e-3)
    return p, d, level_two_params(p, d, air_fraction=fr)


def test_air_fraction_calibration(plant):
    _, d, p2 = plant
    y_max = jax.jit(level_two_cycle)(p2, d.lag, d.on_time).y_max
    assert float(y_max) == pytest.approx(9e-3, abs=1e-8)


def test_lock_equilibrium_balances_spring(plant):
    _, _, p2 = plant
    y_i = jnp.float64(8e-3)
    y_l, k_l = lock_equilibrium(p2, y_i)
    spring = float(p2.k_p * (y_l + p2.delta_p))
    assert spring == pytest.approx(float(lock_force(p2, y_l, y_i)), rel=1e-10)
    assert 0 < float(y_i - y_l) < 1e-3  # a small drop: the swing on top of the lift
    assert float(k_l) > 10 * float(p2.k_p)


# (lag, on_time) for the three cases of Sec. 3.3.1, at 1200 and 5000 rpm timing.
CASES = [(5e-3, 25e-3, 1), (2.0e-3, 3.6e-3, 2), (5e-3, 4e-3, 3)]


@pytest.fixture(scope="module")
def both(plant):
    _, _, p2 = plant
    lags = jnp.array([c[0] for c in CASES])
    ons = jnp.array([c[1] for c in CASES])
    closed = jax.jit(jax.vmap(level_two_cycle, in_axes=(None, 0, 0)))(p2, lags, ons)
    numeric = eqx.filter_jit(jax.vmap(integrate_level_two, in_axes=(None, 0, 0)))(p2, lags, ons)
    return p2, closed, numeric


@pytest.mark.slow
def test_three_cases(both):
    _, closed, _ = both
    assert [int(c) for c in closed.case] == [c[2] for c in CASES]


@pytest.mark.slow
def test_closed_form_events_match_diffrax(both):
    _, c, n = both
    np.testing.assert_allclose(c.t_peak, n.t_peak, atol=1e-10)
    np.testing.assert_allclose(c.y_max, n.y_max, rtol=1e-8)
    # the dwell is linearised in the closed form: its end state agrees to a few um
    np.testing.assert_allclose(c.y_return, n.y_return, atol=3e-6)
    # III-2 by fixed-step RK4 (10 us) against adaptive Tsit5 with an event
    np.testing.assert_allclose(c.t_seat, n.t_seat, atol=5e-6)
    np.testing.assert_allclose(c.v_seat, n.v_seat, rtol=1e-4)


@pytest.mark.slow
def test_closed_form_trace_matches_diffrax(both):
    p2, c, n = both
    t = jnp.arange(0.0, 0.045, 40e-6)
    y_c, _ = jax.vmap(cycle_trace, in_axes=(None, 0, None))(p2, c, t)
    y_n = eqx.filter_jit(eqx.filter_vmap(lambda s: s.lift(t)))(n)
    for i in range(len(CASES)):
        err = jnp.abs(y_c[i] - y_n[i])
        in_dwell = (t >= c.t_peak[i]) & (t < c.t_return[i])
        before = t < c.t_peak[i]
        # up to the peak: the same solution of the same ODEs
        assert float(jnp.max(jnp.where(before, err, 0.0))) < 1e-9
        # inside the dwell the linearised lock stays within twice the drop to the lock
        swing = float(c.y_max[i] - c.y_lock[i])
        assert float(jnp.max(jnp.where(in_dwell, err, 0.0))) < max(2.0 * swing, 1e-6)
        # after the return: exact for cases 2 and 3; in case 1 the linearised dwell leaves
        # a residual oscillation of a few um at the return point
        tol = 1e-5 if CASES[i][2] == 1 else 1e-9
        assert float(jnp.max(jnp.where(t >= c.t_return[i], err, 0.0))) < tol


def test_peak_lift_gradient_matches_finite_difference(plant):
    _, d, p2 = plant

    def peak(cf1, lag):
        q = eqx.tree_at(lambda q: q.c_f1, p2, cf1)
        return level_two_cycle(q, lag, d.on_time).y_max

    peak = jax.jit(peak)
    g = jax.jit(jax.grad(peak, argnums=(0, 1)))(p2.c_f1, d.lag)
    h1, h2 = 1e-3, 1e-7
    fd1 = (peak(p2.c_f1 + h1, d.lag) - peak(p2.c_f1 - h1, d.lag)) / (2 * h1)
    fd2 = (peak(p2.c_f1, d.lag + h2) - peak(p2.c_f1, d.lag - h2)) / (2 * h2)
    assert float(g[0]) == pytest.approx(float(fd1), rel=1e-6)
    assert float(g[1]) == pytest.approx(float(fd2), rel=1e-6)
    assert float(g[0]) < 0 < float(g[1])


@pytest.mark.slow
def test_return_time_gradient_matches_finite_difference(plant):
    _, d, p2 = plant

    def ret(cf2):
        q = eqx.tree_at(lambda q: q.c_f2, p2, cf2)
        return level_two_cycle(q, d.lag, d.on_time).return_time

    ret = jax.jit(ret)
    g = jax.jit(jax.grad(ret))(p2.c_f2)
    h = 1e-2
    fd = (ret(p2.c_f2 + h) - ret(p2.c_f2 - h)) / (2 * h)
    # the seat time interpolates a fixed-step RK4 trajectory: smooth to ~1e-4 relative
    assert float(g) == pytest.approx(float(fd), rel=1e-3)


def test_trace_is_seated_outside_the_event(plant):
    _, d, p2 = plant
    c = jax.jit(level_two_cycle)(p2, d.lag, d.on_time)
    t = jnp.arange(0.0, 0.1, 40e-6)
    y, v = jax.jit(cycle_trace)(p2, c, t)
    assert float(jnp.max(jnp.abs(jnp.where(t < c.t_start, y, 0.0)))) == 0.0
    assert float(jnp.max(jnp.abs(jnp.where(t > c.t_seat, y, 0.0)))) == 0.0
    assert float(jnp.max(y)) == pytest.approx(9e-3, abs=2e-6)
    assert float(jnp.min(y)) >= 0.0


def test_no_recompile_on_new_values(plant):
    _, d, p2 = plant
    n = {"count": 0}

    @jax.jit
    def f(p2, lag):
        n["count"] += 1
        return level_two_cycle(p2, lag, d.on_time).y_max

    f(p2, 4e-3)
    f(eqx.tree_at(lambda q: q.c_f1, p2, jnp.float64(70.0)), 3e-3)
    assert n["count"] == 1


@pytest.mark.slow
def test_model_reduction_recovers_level_two_parameters_from_two_lags():
    """Level-two traces at two lags, one parameter set fitted to both (reduce_level_one)."""
    from epvajax.level_two import reduce_level_one

    p = ej.default_params("bench")
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    truth = dict(c_f1=80.0, c_f2=85.0, air_fraction=0.9, dt1=4.0e-3, dt2=2.5e-3, dt_off=1.0e-3)
    p2 = level_two_params(p, d, dt_off=truth["dt_off"], air_fraction=truth["air_fraction"],
                          c_f1=truth["c_f1"], c_f2=truth["c_f2"], dt1=truth["dt1"],
                          dt2=truth["dt2"])
    t = jnp.arange(2500) * 40e-6
    lags = jnp.array([4.0e-3, 5.5e-3])
    lifts = jnp.stack([cycle_trace(p2, level_two_cycle(p2, lag, d.on_time), t)[0]
                       for lag in lags])
    init = dict(c_f1=60.0, c_f2=60.0, air_fraction=0.8, dt1=3.6e-3, dt2=2.2e-3, dt_off=0.8e-3)
    red = reduce_level_one(p, d, t, lifts, lags=lags, init=init)
    assert float(red.rms) < 1e-7
    for k, v in truth.items():
        assert float(getattr(red, k)) == pytest.approx(v, rel=1e-4), k


def test_model_reduction_rejects_unknown_or_all_fixed_parameters():
    from epvajax._errors import EpvaError
    from epvajax.level_two import FIT_NAMES, reduce_level_one

    p = ej.default_params("bench")
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    t = jnp.arange(10) * 40e-6
    with pytest.raises(EpvaError, match="unknown parameter 'c_f3'"):
        reduce_level_one(p, d, t, jnp.zeros(10), fixed=dict(c_f3=1.0))
    with pytest.raises(EpvaError, match="unknown parameter 'lag'"):
        reduce_level_one(p, d, t, jnp.zeros(10), init=dict(lag=1.0))
    with pytest.raises(EpvaError, match="nothing to fit"):
        reduce_level_one(p, d, t, jnp.zeros(10), fixed={k: 1.0 for k in FIT_NAMES})


@pytest.mark.slow
def test_model_reduction_holds_fixed_parameters():
    """The delays held at their true values: the rest recovered, the held ones unchanged."""
    from epvajax.level_two import reduce_level_one

    p = ej.default_params("bench")
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    truth = dict(c_f1=80.0, c_f2=85.0, air_fraction=0.9, dt1=4.0e-3, dt2=2.5e-3, dt_off=1.0e-3)
    p2 = level_two_params(p, d, **truth)
    t = jnp.arange(2500) * 40e-6
    lift = cycle_trace(p2, level_two_cycle(p2, d.lag, d.on_time), t)[0]
    init = dict(c_f1=60.0, c_f2=60.0, air_fraction=0.8, dt_off=0.8e-3)
    red = reduce_level_one(p, d, t, lift, init=init,
                           fixed=dict(dt1=truth["dt1"], dt2=truth["dt2"]))
    assert float(red.rms) < 1e-7
    assert float(red.dt1) == truth["dt1"] and float(red.dt2) == truth["dt2"]
    for k in ("c_f1", "c_f2", "air_fraction", "dt_off"):
        assert float(getattr(red, k)) == pytest.approx(truth[k], rel=1e-4), k

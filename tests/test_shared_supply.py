"""The shared supply of the 3-valve head (epvajax.level_one Supply, simulate_head)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as ej
from epvajax.level_one import (
    HEAD_INDEX,
    N_STATES,
    Supply,
    head_rest_state,
    head_timing,
    recovery_time,
    simulate_head,
    supply_pressures,
    supply_rates,
    supply_rest,
)

P = ej.default_params("bench")
DT = 5e-5  # s, RK4 step of the stand-in integration (the supply alone)
#: The stand-in's lines: 10 mm^2 (the ports then fill in ~0.1 ms, stable at DT).
LINE = jnp.float64(10e-6)


N_STEPS = 1200  # 60 ms at DT: one compiled integration serves every stand-in test
# jitted once: op-by-op dispatch of the supply's functions would compile each primitive
_rates = jax.jit(supply_rates)
_pressures = jax.jit(supply_pressures)
_rest = jax.jit(supply_rest)


def _bump(tau, width):
    x = jnp.clip(tau / width, 0.0, 1.0)
    return jnp.sin(jnp.pi * x) ** 2


@jax.jit
def _run(supply, s0, amps, leads, width, period):
    """RK4 of the supply alone under smooth draw pulses ``amps`` (3,) kg/s at their peak,
    ``width`` s wide, every ``period`` s, actuator k's ``leads[k]`` s early, with the drawn
    mass as an extra state. **Returns** (times, states (n, 6), drawn mass (n,))."""

    def f(t, x):
        w = amps * _bump(jnp.mod(t + leads, period), width)
        return jnp.concatenate([supply_rates(x[:6], w, supply, P), jnp.sum(w)[None]])

    def step(x, k):
        t = k * DT
        k1 = f(t, x)
        k2 = f(t + DT / 2, x + DT / 2 * k1)
        k3 = f(t + DT / 2, x + DT / 2 * k2)
        k4 = f(t + DT, x + DT * k3)
        x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, x

    _, xs = jax.lax.scan(step, jnp.concatenate([s0, jnp.zeros(1)]), jnp.arange(N_STEPS))
    return jnp.arange(1, N_STEPS + 1) * DT, xs[:, :6], xs[:, 6]


def _integrate(supply, s0=None, amps=(0.0, 0.0, 0.0), leads=(0.0, 0.0, 6e-3), width=1.5e-3,
               period=24e-3):
    s0 = _rest(supply, P) if s0 is None else s0
    return _run(supply, s0, jnp.asarray(amps), jnp.asarray(leads), width, period)


def test_mass_balance_closes():
    """Plenum and port mass change = regulator inflow - the actuators' draws."""
    sup = Supply(line_area=LINE)
    # fill pulses of the head at 9 mm, 5000 rpm: 40 g/s at the peak in each intake port,
    # 30 g/s in the exhaust's, 1.5 ms wide, every 24 ms, the exhaust 6 ms earlier
    _, s, drawn = _integrate(sup, amps=(40e-3, 40e-3, 30e-3))
    stored = s[:, 0] + s[:, 2:5].sum(axis=1) - (s[0, 0] + s[0, 2:5].sum())
    # the first sample is after one step: compare increments from there
    inflow = s[:, 5] - s[0, 5]
    np.testing.assert_allclose(stored, inflow - (drawn - drawn[0]), rtol=0, atol=1e-12)
    assert float(s[-1, 5]) > 0.5 * float(drawn[-1])  # the regulator let in most of it
    p_t, _ = _pressures(s[-1], sup, P)
    assert float(p_t) < float(sup.set_point)  # and the plenum droops while drawn on


def test_rest_at_set_point_and_return_to_it_without_draw():
    """No draw: the rest state has zero rates; from below the set point it returns to it."""
    sup = Supply(line_area=LINE)
    rates = _rates(_rest(sup, P), jnp.zeros(3), sup, P)
    np.testing.assert_allclose(np.asarray(rates), 0.0, atol=1e-12)
    s0 = _rest(sup, P)
    rt = P.gas_r * P.t_atm
    s0 = s0.at[0].add(-3 * ej.units.PSI * sup.volume / rt)  # plenum 3 psi low
    _, s, _ = _integrate(sup, s0)
    p_t, p_k = _pressures(s[-1], sup, P)
    assert abs(float(p_t - sup.set_point)) < 0.01 * ej.units.PSI
    np.testing.assert_allclose(np.asarray(p_k), float(p_t), atol=0.01 * ej.units.PSI)


def test_sag_recovers_with_recovery_time():
    """A draw makes the plenum sag; after it stops the sag decays as exp(-t / tau_p) with
    tau_p = recovery_time (the regulator's lag made small to isolate the plenum's)."""
    sup = Supply(reg_tau=jnp.float64(0.1e-3), volume=jnp.float64(1e-3), line_area=LINE)
    tau = float(jax.jit(recovery_time)(sup, P))
    t_off = 0.02  # one smooth draw of 2 g/s per port at its peak, over [0, t_off]
    t, s, _ = _integrate(sup, amps=(2e-3, 2e-3, 2e-3), leads=(0.0, 0.0, 0.0), width=t_off,
                         period=1.0)
    p_t, _ = jax.jit(jax.vmap(_pressures, in_axes=(0, None, None)))(s, sup, P)
    sag = np.asarray(sup.set_point - p_t)
    i0 = np.searchsorted(np.asarray(t), t_off + 0.5 * tau)
    i1 = np.searchsorted(np.asarray(t), t_off + 1.5 * tau)
    assert sag[i0] > 0.1 * ej.units.PSI  # it did sag
    np.testing.assert_allclose(sag[i1] / sag[i0], np.exp(-1.0), rtol=0.05)


@pytest.mark.slow
def test_stiff_supply_head_reproduces_single_actuator():
    """A huge plenum, ports and lines: each intake actuator of the head lifts as the single
    actuator on its fixed supply (one period, 5000 rpm)."""
    op = ej.OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0)
    d = op.drive()
    big = Supply(volume=jnp.float64(10.0), port_volume=jnp.float64(1.0),
                 line_area=jnp.float64(1e-2), set_point=d.supply)
    timing = head_timing(d, d)
    y0 = head_rest_state(P, big, timing)
    tr, _ = simulate_head(P, big, timing, y0, 600, 40e-6)
    single = ej.simulate(P, op, 1)
    assert int(tr.result) == 0
    for k in (0, 1):
        np.testing.assert_allclose(np.asarray(tr.lift(k))[:599], np.asarray(single.lift)[:599],
                                   atol=2e-6)
    assert HEAD_INDEX["m_plenum"] == 3 * N_STATES

"""Plants for the intake loop: the level-two model or the level-one model, with variation.

A plant takes one cycle's solenoid commands and returns what the bench measures (lift with
sensor noise, both coil currents at the 40 us sample rate) and the true per-cycle figures.

Cycle-to-cycle variation (:class:`Variation`), the same mechanism for both plants:

- a **slow, correlated** part: the supply pressure's drift over many cycles (the
  regulator and compressor), an AR(1) process per cycle
  ``s_{k+1} = rho s_k + sqrt(1 - rho^2) sigma w_k``;
- an **independent** part: a white cycle-to-cycle supply fluctuation (``plenum_sigma``, a
  modelling choice at 5000 rpm, see :mod:`._variation`), each solenoid's delay jitter (per
  cycle, Gaussian) and the sensor noise (per sample).

A per-cycle integrator can only remove the first (the second is new every cycle); the
calibration of the mix is in :mod:`._variation` and ``docs/CONTROL.md``.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from .._operating import Drive
from ..level_one import (
    VELOCITY_INDEX,
    Supply,
    cycle_metrics,
    head_rest_state,
    head_timing,
    rest_state,
    simulate_cycle,
    simulate_head,
)
from ..level_two import LevelTwoParams, cycle_trace, level_two_cycle
from ._current import CurrentShape, solenoid_current


class Variation(eqx.Module):
    """Cycle-to-cycle variation of a plant (SI). All zero: a noise-free plant."""

    supply_sigma: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.0))  # Pa
    supply_rho: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.95))  # per cycle
    dt1_sigma: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.0))  # s
    dt2_sigma: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.0))  # s
    plenum_sigma: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.0))  # Pa
    noise: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.0))  # m, sensor
    current_noise: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.0))  # A


class Command(eqx.Module):
    """One cycle's solenoid commands, s from the cycle's start."""

    t_on1: jnp.ndarray  # solenoid 1 on
    lag: jnp.ndarray  # solenoid 2 on, after solenoid 1 (delta1 hat)
    t_off1: jnp.ndarray  # solenoid 1 off


class Measurement(eqx.Module):
    """What the bench records in one cycle, and the plant's true figures."""

    lift: jnp.ndarray  # measured lift at the samples, m
    i1: jnp.ndarray  # coil currents, A
    i2: jnp.ndarray
    true_peak: jnp.ndarray  # m
    true_opening: jnp.ndarray  # s
    true_closing: jnp.ndarray  # s
    true_integral: jnp.ndarray  # m s
    supply_dev: jnp.ndarray  # the cycle's supply deviation from nominal, Pa
    ok: jnp.ndarray  # bool: the plant's solve succeeded


class _Noise(eqx.Module):
    supply: jnp.ndarray  # correlated supply deviation, Pa (the AR(1) state)


def _draws(key, var: Variation, state: _Noise, n):
    """One cycle's draws: the new AR(1) state, the cycle's total supply deviation (slow
    plus plenum, Pa), the solenoid jitters (s), sensor and current noise."""
    k1, k2, k3, k4, k5, k6, k7 = jax.random.split(key, 7)
    w = jax.random.normal(k1)
    innovation = jnp.sqrt(1.0 - var.supply_rho**2) * var.supply_sigma * w
    slow = var.supply_rho * state.supply + innovation
    supply = slow + var.plenum_sigma * jax.random.normal(k7)
    j1 = var.dt1_sigma * jax.random.normal(k2)
    j2 = var.dt2_sigma * jax.random.normal(k3)
    sensor = var.noise * jax.random.normal(k4, (n,))
    ci1 = var.current_noise * jax.random.normal(k5, (n,))
    ci2 = var.current_noise * jax.random.normal(k6, (n,))
    return _Noise(slow), supply, j1, j2, sensor, ci1, ci2


def initial_noise_state(key, var: Variation):
    """Stationary start of the AR(1) supply deviation."""
    return _Noise(var.supply_sigma * jax.random.normal(key))


def _true_metrics(t, lift, vel):
    m = cycle_metrics(t, lift, vel)
    return m.peak_lift, m.opening_time, m.closing_time, m.lift_integral


class LevelTwoPlant(eqx.Module):
    """The level-two model as the plant (noise-free unless ``variation`` asks)."""

    p2: LevelTwoParams
    a_p: jnp.ndarray  # m^2, to turn a supply deviation into an air-force deviation
    air_fraction: jnp.ndarray
    variation: Variation
    shape: CurrentShape
    n_samples: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def init(self, key):
        return initial_noise_state(key, self.variation)

    def step(self, state, cmd: Command, key):
        t = jnp.arange(self.n_samples) * self.dt
        state, supply, j1, j2, sensor, ci1, ci2 = _draws(key, self.variation, state,
                                                         self.n_samples)
        p2 = self.p2
        dt1 = p2.dt1 + j1
        dt2 = p2.dt2 + j2
        f_air = p2.f_air + self.air_fraction * self.a_p * supply
        pk = eqx.tree_at(lambda q: (q.dt1, q.dt2, q.f_air), p2, (dt1, dt2, f_air))
        on_time = cmd.t_off1 - cmd.t_on1
        cyc = level_two_cycle(pk, cmd.lag, on_time)
        lift, vel = cycle_trace(pk, cyc, t - cmd.t_on1)
        i1 = solenoid_current(t, cmd.t_on1, cmd.t_off1, dt1, self.shape) + ci1
        t_on2 = cmd.t_on1 + cmd.lag
        i2 = solenoid_current(t, t_on2, t_on2 + on_time, dt2, self.shape) + ci2
        peak, opening, closing, integral = _true_metrics(t, lift, vel)
        return state, Measurement(
            lift=lift + sensor,
            i1=i1,
            i2=i2,
            true_peak=peak,
            true_opening=opening,
            true_closing=closing,
            true_integral=integral,
            supply_dev=supply,
            ok=jnp.isfinite(peak),
        )


def _place(t_rel, t_trace, x):
    """A trace channel ``x`` on ``t_trace`` resampled at the cycle's times ``t_rel`` (each
    relative to the cycle's first solenoid edge), non-finite samples held at the first."""
    x = jnp.where(jnp.isfinite(x), x, x[0])
    return jnp.interp(t_rel, t_trace, x, left=x[0], right=x[-1])


class LevelOnePlant(eqx.Module):
    """The level-one model (``epvajax.simulate_cycle``) as the plant.

    Solenoid delay jitter enters as a shift of each solenoid's command edge as the coil
    sees it (a driver's timing jitter), the supply drift as the cycle's supply pressure.
    The level-one state is carried from cycle to cycle; each cycle is simulated over one
    period from the solenoid-1 edge and placed on the cycle's sample grid by interpolation
    (the valve is at rest around the edge, so a shift of the edge by the opening-timing
    loop does not change the physics).
    """

    params: object  # epvajax.Params
    drive: Drive  # nominal drive (supply, oil, period); on_time and lag come per cycle
    variation: Variation
    n_samples: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    #: the solve's derivative mode (``epvajax.simulate_cycle``'s ``adjoint``): None the
    #: reverse-mode stored-step adjoint; ``"forward"`` diffrax's forward mode (``jax.jvp``)
    adjoint: object = eqx.field(static=True, default=None)

    def init(self, key):
        return (initial_noise_state(key, self.variation), rest_state(self.params, self.drive))

    def step(self, state, cmd: Command, key):
        noise, y = state
        noise, supply, j1, j2, sensor, ci1, ci2 = _draws(key, self.variation, noise,
                                                         self.n_samples)
        t = jnp.arange(self.n_samples) * self.dt
        on_time = cmd.t_off1 - cmd.t_on1
        drive = Drive(
            supply=self.drive.supply + supply,
            oil=self.drive.oil,
            period=self.drive.period,
            on_time=on_time - j1,
            lag=cmd.lag + j2 - j1,
        )
        tr, y_end = simulate_cycle(self.params, drive, y, self.n_samples, self.dt,
                                   adjoint=self.adjoint)
        shift = cmd.t_on1 + j1

        place = functools.partial(_place, t - shift, tr.t)

        lift = jnp.maximum(place(tr.lift), 0.0)
        vel = place(tr.velocity)
        peak, opening, closing, integral = _true_metrics(t, lift, vel)
        ok = (tr.result == 0) & jnp.isfinite(peak)
        return (noise, y_end), Measurement(
            lift=lift + sensor,
            i1=place(tr.sol1_current) + ci1,
            i2=place(tr.sol2_current) + ci2,
            true_peak=peak,
            true_opening=opening,
            true_closing=closing,
            true_integral=integral,
            supply_dev=supply,
            ok=ok,
        )


class HeadPlant(eqx.Module):
    """The level-one head on its shared supply as the plant (thesis Sec. 5.2.1, L1783).

    Both intake actuators run the loop's commands in phase (the same delay jitter), the
    exhaust actuator its fixed drive ``exhaust`` ``EXHAUST_LEAD_DEG`` earlier, all three
    on the plenum and regulator of ``supply`` (:func:`epvajax.level_one.simulate_head`);
    the lift is intake actuator 0's. The variation's supply deviation (its slow drift and,
    if nonzero, ``plenum_sigma``) moves the regulator's set point; the plenum itself sags
    with the draw. State carried from cycle to cycle: the noise and the head's state.
    """

    params: object  # epvajax.Params, shared by the three actuators
    drive: Drive  # nominal intake drive (oil, period); on_time and lag come per cycle
    exhaust: Drive  # the exhaust actuator's drive (its supply is unused)
    supply: Supply
    variation: Variation
    n_samples: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def init(self, key):
        timing = head_timing(self.drive, self.exhaust)
        return (initial_noise_state(key, self.variation),
                head_rest_state(self.params, self.supply, timing))

    def step(self, state, cmd: Command, key):
        noise, y = state
        noise, dev, j1, j2, sensor, ci1, ci2 = _draws(key, self.variation, noise,
                                                      self.n_samples)
        t = jnp.arange(self.n_samples) * self.dt
        on_time = cmd.t_off1 - cmd.t_on1
        intake = eqx.tree_at(lambda d: (d.on_time, d.lag), self.drive,
                             (on_time - j1, cmd.lag + j2 - j1))
        sup = eqx.tree_at(lambda s: s.set_point, self.supply, self.supply.set_point + dev)
        tr, y_end = simulate_head(self.params, sup, head_timing(intake, self.exhaust), y,
                                  self.n_samples, self.dt)
        shift = cmd.t_on1 + j1
        col = lambda i: tr.states[:, i]  # noqa: E731

        place = functools.partial(_place, t - shift, tr.t)

        lift = jnp.maximum(place(tr.lift(0)), 0.0)
        vel = place(col(VELOCITY_INDEX))
        peak, opening, closing, integral = _true_metrics(t, lift, vel)
        return (noise, y_end), Measurement(
            lift=lift + sensor,
            i1=place(col(0)) + ci1,
            i2=place(col(1)) + ci2,
            true_peak=peak,
            true_opening=opening,
            true_closing=closing,
            true_integral=integral,
            supply_dev=jnp.nanmean(tr.p_ports[:, 0]) - self.supply.set_point,
            ok=(tr.result == 0) & jnp.isfinite(peak),
        )

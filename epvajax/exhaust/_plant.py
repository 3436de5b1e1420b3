"""The exhaust actuator as a plant: the level-two model with the back-pressure force,
Eqs. (4.1)-(4.2) with (3.2)-(3.6), stepped at fixed RK4 substeps inside ``lax.scan``.

Equation of motion (lift x from the seat, m; positive opening):

$$M\\ddot x = f_{air}\\,\\mathbb 1_{pulse} + f_{oil}(x) - K_p(x + \\delta_p) - c\\,\\dot x
  - F_b + F_{seat} + F_{damper},$$

- the pulse ``[dt1, t_sol2 + dt2)`` carries the air force ``f_air = A_p (P_supply - P_atm)``
  (Eq. 4.2; solenoid 2 commanded at ``t_sol2``);
- the oil on the cap ``f_oil = A_cap (P_oil - P_atm)`` acts throughout, as in the level-two
  model of chapter 3 (``epvajax.level_two``); after the first peak the check valve shuts
  and the oil lock of Eqs. (3.2)-(3.4) holds the valve (:func:`epvajax.level_two.lock_force`),
  ratcheting up if the valve rises further (oil refills);
- damping ``c_f1`` opening, ``c_dwell`` in the lock, ``c_f2`` after the release of
  solenoid 1 (``on_time + dt_off``), with the damper's extra force below ``p_1`` (3.6);
- ``F_b = (P - P_atm) A_valve`` (Eq. 4.9) from the gas model of :mod:`._cylinder`;
- the seat is a one-sided stiff penalty (``k_seat``, ``c_seat``), as in the level-one model.

The thesis's (4.2) puts the oil force into the pulse as well; here it stays on after
solenoid 2, as the level-two model has it (the oil is fed from the supply through the
latch's check valve, which solenoid 2 does not switch). See docs/EXHAUST.md.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ..level_two import damper_excess_force, lock_force
from ._cylinder import CycleGas, back_force, gas_rate

_LIFT_OFF = 0.1e-3  # m: the latch can lock only once the valve has left the seat by this


class PlantState(eqx.Module):
    """State of the exhaust plant (SI)."""

    x: jnp.ndarray  # m, lift
    v: jnp.ndarray  # m/s
    m: jnp.ndarray  # kg, back-pressure gas mass
    y_i: jnp.ndarray  # m, highest lift so far (lock position, Eq. 3.4)
    locked: jnp.ndarray  # bool, latch engaged


class Timing(eqx.Module):
    """Switching times of one cycle, s from the solenoid-1 command."""

    pulse_on: jnp.ndarray  # dt1
    pulse_off: jnp.ndarray  # t_sol2 + dt2 (inf while solenoid 2 has not been commanded)
    release: jnp.ndarray  # on_time + dt_off


def _accel(kind, x, v, m, y_i, locked, pulse, released, t, p2, gas: CycleGas, params, s):
    dm, p_gas = gas_rate(kind, m, x, t, gas, params, s)
    hold = locked & ~released
    f_oil = jnp.where(hold, lock_force(p2, x, jnp.maximum(y_i, x)), p2.f_oil)
    c = jnp.where(released, p2.c_f2, jnp.where(locked, p2.c_dwell, p2.c_f1))
    pen = -x
    f_seat = jnp.where(pen > 0.0, jnp.maximum(params.k_seat * pen - params.c_seat * v, 0.0), 0.0)
    f_damp = jnp.where(released, damper_excess_force(p2, x, v), 0.0)
    f = (
        p2.f_air * pulse  # pulse: a flag, or the substep's covered fraction (smooth)
        + f_oil
        - p2.k_p * (x + p2.delta_p)
        - c * v
        - back_force(p_gas, params)
        + f_seat
        + f_damp
    )
    return f / p2.mass, dm, p_gas


def plant_step(kind, st: PlantState, t, h, n_sub, tm: Timing, p2, gas, params, s,
               smooth: bool = False):  # fmt: skip
    """Advance the plant from t to t + h by n_sub RK4 substeps (static n_sub).

    The pulse and release flags are taken at each substep's start: the switching times
    lie on the substep grid when dt1, dt2, dt_off and the solenoid commands do. With
    ``smooth`` (static) the air force of a substep is ``f_air`` times the fraction of the
    substep before ``pulse_off`` (its mean over the substep), so the state is continuous
    and piecewise differentiable in a pulse end off the grid.
    Returns the new state and the gas pressure at t (Pa abs).
    """
    hs = h / n_sub
    _, _, p_start = _accel(
        kind, st.x, st.v, st.m, st.y_i, st.locked, False, False, t, p2, gas, params, s
    )
    for i in range(n_sub):
        t0 = t + i * hs
        pulse = (t0 >= tm.pulse_on - 1e-12) & (t0 < tm.pulse_off - 1e-12)
        if smooth:
            pulse = (t0 >= tm.pulse_on - 1e-12) * jnp.clip((tm.pulse_off - t0) / hs, 0.0, 1.0)
        rel = t0 >= tm.release - 1e-12

        def f(x, v, m, tt, pulse=pulse, rel=rel):
            a, dm, _ = _accel(kind, x, v, m, st.y_i, st.locked, pulse, rel, tt, p2, gas, params, s)
            return v, a, dm

        x, v, m = st.x, st.v, st.m
        k1 = f(x, v, m, t0)
        k2 = f(x + 0.5 * hs * k1[0], v + 0.5 * hs * k1[1], m + 0.5 * hs * k1[2], t0 + 0.5 * hs)
        k3 = f(x + 0.5 * hs * k2[0], v + 0.5 * hs * k2[1], m + 0.5 * hs * k2[2], t0 + 0.5 * hs)
        k4 = f(x + hs * k3[0], v + hs * k3[1], m + hs * k3[2], t0 + hs)
        x = x + hs / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + hs / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        m = m + hs / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        y_i = jnp.maximum(st.y_i, x)
        locked = st.locked | ((v < 0.0) & (y_i > _LIFT_OFF) & ~rel)
        st = PlantState(x=x, v=v, m=m, y_i=jnp.where(rel, st.y_i, y_i), locked=locked)
    return st, p_start

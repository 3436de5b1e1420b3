"""Back pressure on the exhaust valve: in-cylinder blowdown (Eqs. 4.3-4.9) and the bench's
pressurised chamber (Sec. 5.2.1).

Both are one gas mass ``m`` (kg) as state, emptied through the valve's curtain area
``A_ex = 2 pi r_valve x`` (Eq. 4.3) by the choked/unchoked law of Eqs. (4.3)-(4.5), which is
the same function as Eq. (2.8) (the print of (4.5) lost its square root, THESIS-NOTES):
:func:`epvajax.level_one.mass_flow`, exact critical ratio, laminar band near ratio 1.

- ``blowdown``: the cylinder over the piston. Volume from the slider-crank (4.8), written
  correctly, ``s = r [1 + L/r - cos(theta) - sqrt((L/r)^2 - sin^2(theta))]``, plus the
  clearance volume from the compression ratio (4.7 has none): ``V = V_c + A_cyl s``.
  The thesis took k, R and T_cyl from a WAVE run; here the gas left behind expands
  isentropically (adiabatic quasi-steady blowdown), so with (4.6)-(4.7)
  ``P = P_0 (m V_0 / (m_0 V))^k`` and ``T = T_0 (P/P_0)^((k-1)/k)``; ``P_0`` is the pressure at
  exhaust valve opening (EVO), drawn per cycle (:func:`draw_p_evo`).
- ``chamber``: an isothermal volume fed from the 65 psi supply through a restriction and
  emptied through the valve; it recovers between openings (to about 60 psi at 600 rpm);
  its pressure at each opening is further lowered by a uniform draw in [0, 14.5 psi]
  (:func:`draw_chamber_drop`), the variation the thesis reports (Sec. 4.5).

Pressures here are absolute (Pa); the force on the valve is gauge, Eq. (4.9):
``F_b = (P - P_atm) A_valve``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..level_one import mass_flow
from ._settings import ExhaustSettings

KINDS = ("blowdown", "chamber")


def piston_position(theta, s: ExhaustSettings):
    """Piston distance from TDC, m, Eq. (4.8) with the corrected root (L/r)^2 - sin^2."""
    lr = s.rod / s.crank
    return s.crank * (1.0 + lr - jnp.cos(theta) - jnp.sqrt(lr**2 - jnp.sin(theta) ** 2))


def cylinder_volume(theta, s: ExhaustSettings):
    """Cylinder volume, m^3: clearance V_c plus A_cyl times the piston position (Eq. 4.7)."""
    return s.v_clearance + s.a_cyl * piston_position(theta, s)


def crank_angle(t, t_evo, omega, s: ExhaustSettings):
    """Crank angle (rad ATDC firing) at time t: theta_evo at t_evo, turning at omega rad/s."""
    return s.theta_evo + omega * (t - t_evo)


def valve_area(params):
    """Valve face area A_valve = pi r_valve^2, m^2 (Eq. 4.9)."""
    return jnp.pi * params.r_valve**2


def curtain_area(x, params):
    """Flow area A_ex = 2 pi r_valve x, m^2 (Eq. 4.3); zero when seated."""
    return 2.0 * jnp.pi * params.r_valve * jnp.maximum(x, 0.0)


class CycleGas(eqx.Module):
    """Per-cycle constants of the back-pressure gas (SI): reference state at EVO."""

    p0: jnp.ndarray  # Pa abs, pressure at the reference point (EVO for blowdown)
    v0: jnp.ndarray  # m^3, volume there
    m0: jnp.ndarray  # kg, gas mass there
    t0: jnp.ndarray  # K, temperature there
    t_evo: jnp.ndarray  # s, time of the reference point from solenoid 1 on
    omega: jnp.ndarray  # rad/s, crank speed


def blowdown_gas(p_evo_gauge, t_evo, omega, params, s: ExhaustSettings) -> CycleGas:
    """Cylinder gas at EVO: P_0 (gauge in, absolute kept), V_0 from the crank, m_0 (Eq. 4.6)."""
    p0 = params.p_atm + p_evo_gauge
    v0 = cylinder_volume(s.theta_evo + 0.0 * t_evo, s)
    m0 = p0 * v0 / (s.gas_r * s.t_evo)
    return CycleGas(p0=p0, v0=v0, m0=m0, t0=s.t_evo + 0.0 * p0, t_evo=t_evo, omega=omega)


def chamber_gas(params, s: ExhaustSettings, omega) -> CycleGas:
    """Chamber constants (volume and temperature fixed; the mass is the state)."""
    p0 = params.p_atm + s.chamber_supply
    m0 = p0 * s.chamber_volume / (params.gas_r * s.chamber_temp)
    z = 0.0 * p0
    return CycleGas(p0=p0, v0=s.chamber_volume + z, m0=m0, t0=s.chamber_temp + z, t_evo=z, omega=omega + z)


def gas_state(kind: str, m, t, gas: CycleGas, params, s: ExhaustSettings):
    """(P abs, T, V) of the back-pressure gas of mass m at time t.

    Blowdown: burned gas (``s.gas_k``, ``s.gas_r``), isentropic. Chamber: air
    (``params.gas_k``, ``params.gas_r``), isothermal at ``s.chamber_temp``.
    """
    if kind == "blowdown":
        v = cylinder_volume(crank_angle(t, gas.t_evo, gas.omega, s), s)
        ratio = jnp.maximum(m, 0.0) * gas.v0 / (gas.m0 * v)
        p = gas.p0 * ratio**s.gas_k
        temp = gas.t0 * ratio ** (s.gas_k - 1.0)
        return p, temp, v
    if kind == "chamber":
        p = jnp.maximum(m, 0.0) * params.gas_r * s.chamber_temp / s.chamber_volume
        return p, s.chamber_temp + 0.0 * p, s.chamber_volume + 0.0 * p
    raise ValueError(f"unknown back-pressure kind {kind!r}; valid: {', '.join(KINDS)}")


def gas_rate(kind: str, m, x, t, gas: CycleGas, params, s: ExhaustSettings):
    """dm/dt of the back-pressure gas (kg/s) and its pressure (Pa abs), Eqs. (4.3)-(4.6)."""
    p, temp, _ = gas_state(kind, m, t, gas, params, s)
    k, rg = (params.gas_k, params.gas_r) if kind == "chamber" else (s.gas_k, s.gas_r)
    # Flow out through the curtain; the exhaust port is at ambient (gauge 0), Eq. (4.3)
    out, _ = mass_flow(s.cd_ex * curtain_area(x, params), p, temp, params.p_atm, temp, k, rg)
    if kind == "chamber":
        p_sup = params.p_atm + s.chamber_supply
        inflow, _ = mass_flow(s.chamber_cd_area, p_sup, s.chamber_temp, p, temp, k, rg)
        return inflow - out, p
    return -out, p


def back_force(p, params):
    """F_b = (P - P_atm) A_valve, N (gauge, Eq. 4.9), positive closing."""
    return (p - params.p_atm) * valve_area(params)


def draw_p_evo(key, n, s: ExhaustSettings):
    """n gauge pressures at EVO, Pa: p_evo + sigma N(0, 1) truncated at +-p_evo_clip."""
    lo = -s.p_evo_clip / s.p_evo_sigma
    z = jax.random.truncated_normal(key, lo, -lo, (n,), dtype=jnp.float64)
    return s.p_evo + s.p_evo_sigma * z


def draw_chamber_drop(key, n, s: ExhaustSettings):
    """n pressure drops, Pa, uniform in [0, chamber_var] (the Sec. 4.5 variation)."""
    return s.chamber_var * jax.random.uniform(key, (n,), dtype=jnp.float64)

"""The parameter pytree of the EPVA models, with named presets.

All values are SI. The thesis gives no numbers for the hardware, so every value below was
chosen as a physically plausible figure and then calibrated to the responses the thesis
describes (Sec. 2.4.2 for ``chapter2``, Tables 5.1-5.3 for ``bench``). The unit, the
source or reasoning and the valid range of each value are in :data:`PARAM_INFO` (and in
``docs/MODEL.md``); :data:`PARAM_RELATIONS` are the relations between parameters, and
:func:`check_params` refuses concrete values that break either.

Public names of the parameters users fit (stable): ``c_f``, ``cd_in``, ``cd_out``,
``alpha_p``, ``cd_in_l``, ``cd_out_l``, ``alpha_l``, ``cd_oil_in``, ``cd_oil_out``; the
level-two ``c_f1``, ``c_f2``, ``c_dwell``, ``dt1``, ``dt2``.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._errors import EpvaError

_INF = math.inf


class ParamRange(NamedTuple):
    """The interval a parameter's value must lie in (SI units).

    ``low`` and ``high`` are the ends (``math.inf`` for an open end); ``low_closed`` and
    ``high_closed`` whether the end itself is allowed: ``(0, inf)`` is
    ``ParamRange(0.0, inf)``, ``(0, 1]`` is ``ParamRange(0.0, 1.0, high_closed=True)``.
    """

    low: float
    high: float
    low_closed: bool = False
    high_closed: bool = False

    def contains(self, value) -> bool:
        """Whether the value (a float, or every element of an array) lies in the range;
        NaN never does."""
        v = np.asarray(value, dtype=np.float64)
        above = v >= self.low if self.low_closed else v > self.low
        below = v <= self.high if self.high_closed else v < self.high
        return bool(np.all(above & below))

    def describe(self) -> str:
        """The range as text, e.g. ``(0, inf)``, ``[0, inf)`` or ``(0, 1]``."""
        lo = "[" if self.low_closed else "("
        hi = "]" if self.high_closed else ")"
        return f"{lo}{self.low:.6g}, {self.high:.6g}{hi}"


class ParamInfo(NamedTuple):
    """What :data:`PARAM_INFO` holds per parameter: its SI unit, a description, the source
    or reasoning of its preset values, and its valid :class:`ParamRange`."""

    unit: str
    description: str
    source: str
    range: ParamRange


# Ranges: what the physics of each quantity allows (docs/MODEL.md, "Parameters").
_POS = ParamRange(0.0, _INF)  # masses, stiffnesses, lengths, areas, volumes, dampings, ...
_NONNEG = ParamRange(0.0, _INF, low_closed=True)  # preloads, extra volumes, delays: 0 is physical
#: discharge coefficients: no orifice passes more than the ideal flow
_CD = ParamRange(0.0, 1.0, high_closed=True)
#: heat-loss factors: 1 adiabatic; the isothermal lower limit 1/gas_k is a relation (Eq. 2.20)
_ALPHA = ParamRange(0.0, 1.0, high_closed=True)
#: ratio of specific heats: cp = cv + R > cv, and cv >= 3/2 R for any ideal gas (monatomic)
_GAS_K = ParamRange(1.0, 5.0 / 3.0, high_closed=True)
_RANGES = {
    "gas_k": _GAS_K,
    "sol_r_off": _NONNEG,  # 0: a plain freewheel diode, no clamp resistance
    "spool_delta": _NONNEG,
    "delta_cl": _NONNEG,
    "delta_p": _NONNEG,
    "cup_volume": _NONNEG,  # 0: the instantaneous cups of Sec. 2.2
    "p_vapour": _NONNEG,  # absolute pressure; 0 = cavitation at vacuum
    "dt1": _NONNEG,
    "dt2": _NONNEG,
    "alpha_p": _ALPHA,
    "alpha_l": _ALPHA,
}

# name: (unit, description, source or reasoning). Values live in the presets below.
_INFO: dict[str, tuple[str, str, str]] = {
    # --- ambient and gas
    "p_atm": ("Pa", "ambient pressure", "ISO 2533 standard atmosphere"),
    "t_atm": ("K", "ambient and supply temperature", "thesis Sec. 2.3.1: T_in = T_atm = 295 K"),
    "gas_r": ("J/(kg K)", "gas constant of air", "dry air, 287.05"),
    "gas_k": ("-", "ratio of specific heats of air", "diatomic ideal gas, 1.4"),
    # --- solenoids (Eqs. 2.54-2.55), both alike
    "sol_v": ("V", "driver supply voltage", "12 V automotive driver (thesis: IGBT/MOSFET switch)"),
    "sol_r": ("ohm", "coil resistance incl. 0.5 ohm sense resistor", "small push-pull solenoid class of the STP2416; gives ~2 A hold"),
    "sol_r_off": ("ohm", "extra resistance of the flyback clamp while off", "fast-release driver (thesis Sec. 3.4.2); sets the ~0.5 ms release; bench: calibrated to Table 5.2"),
    "sol_l0": ("H", "coil inductance at the open gap", "tau = L/R ~ 2 ms: electrical part of the 2-3 ms delay (Sec. 2.3.2)"),
    "sol_a": ("m", "force-law gap constant a of Eq. (2.55)", "calibrated to the 2-3 ms solenoid delay"),
    "sol_b": ("N/A^2", "force-law gain b of Eq. (2.55)", "calibrated: a few N at ~1.5 A, class of small push-pull solenoids"),
    "sol_gap0": ("m", "armature gap at rest (= spool travel)", "equal to spool travel"),
    # --- spool valves (Eq. 2.53), both alike
    "spool_m": ("kg", "spool plus armature mass", "10 g, small armature and spool"),
    "spool_c": ("N s/m", "spool friction damping", "near critical with the stop contact; chosen"),
    "spool_k": ("N/m", "spool return spring rate", "1.5 N/mm, small return spring"),
    "spool_delta": ("m", "spool spring preload compression", "3 N preload with spool_k"),
    "spool_travel": ("m", "spool travel x_0 of Eq. (2.53)", "0.8 mm, typical for a small 3/2 spool"),
    # --- port valves (Eqs. 2.33-2.34, 2.51-2.52)
    "r1": ("m", "inner (port) radius of the port valves", "4 mm port (Fig 2.4), chosen to charge the chamber in ~1 ms"),
    "r2": ("m", "outer radius of the port valves", "6 mm, gives the area difference that keeps them shut"),
    "m_cr": ("kg", "inlet port valve mass", "5 g light poppet"),
    "c_cr": ("N s/m", "inlet port valve damping", "zeta ~ 0.3 on k_cr: closes in ~2 ms on its spring (lighter damping keeps the solver off the stiff laminar regime longer than needed)"),
    "k_cr": ("N/m", "inlet port valve spring", "0.5 N/mm light return spring"),
    "w_max": ("m", "inlet port valve travel", "1.5 mm"),
    "m_cl": ("kg", "outlet port valve mass", "5 g light poppet"),
    "c_cl": ("N s/m", "outlet port valve damping", "as inlet"),
    "k_cl": ("N/m", "outlet port valve spring", "as inlet"),
    "delta_cl": ("m", "outlet port valve spring preload compression", "keeps it seated at rest (0.5 N)"),
    "z_max": ("m", "outlet port valve travel", "1.5 mm"),
    "cup_volume": ("m^3", "air volume of each port valve's cup (behind the poppet, with its passage to the spool) with the valve fully open; 0 = cups follow the spools instantly", "chapter2: 0 (the instantaneous cups of Sec. 2.2); bench: 1 cm^3 chosen (12 mm cup bore 9 mm deep with its drilling); the cup's blow-down gives Delta t_1 > Delta t_2 (Sec. 3.3.1; docs/MODEL.md)"),
    "cup_port_area": ("m^2", "effective flow area C_d A of the spool port that fills or vents a port-valve cup (each path)", "calibrated on the bench to Tables 5.1-5.3 (a 2.1 mm spool port at C_d 0.7; cup time constant 2.0 ms); unused while cup_volume = 0"),
    # --- actuator chamber (Eqs. 2.1-2.22)
    "r_p": ("m", "actuator piston radius", "calibrated to the Sec. 2.4.2 lifts"),
    "v_dead_p": ("m^3", "chamber dead volume at y = 0", "ports and clearance; regularises Eq. (2.20) at y = 0"),
    "cd_in": ("-", "chamber inlet discharge coefficient C_din", "calibrated; sharp-edged orifice 0.6-0.85"),
    "cd_out": ("-", "chamber outlet discharge coefficient C_dout", "calibrated"),
    "alpha_p": ("-", "chamber heat-loss factor alpha_p of Eq. (2.20)", "1 = adiabatic, 1/k = isothermal; calibrated"),
    "v_dead_l": ("m^3", "outlet-valve control volume at z = 0", "2 cm^3 of passages; regularises Eq. (2.48) at z = 0"),
    "cd_in_l": ("-", "outlet-valve volume inlet discharge coefficient C_dinL", "as cd_out"),
    "cd_out_l": ("-", "outlet-valve volume exhaust discharge coefficient C_doutL", "as cd_out"),
    "alpha_l": ("-", "outlet-valve volume heat-loss factor alpha_L", "as alpha_p"),
    # --- piston and valve (Eqs. 2.23-2.24)
    "mass": ("kg", "moving mass M = M_piston + M_valve + M_spring/3 + M_cap", "~0.1 kg (THESIS-NOTES lead)"),
    "c_f": ("N s/m", "piston/valve viscous damping C_f", "near critical, cf. bench C_f1 = 55-80 (Sec. 3.3)"),
    "k_p": ("N/m", "valve spring rate K_p", "10-20 kN/m (THESIS-NOTES lead), calibrated to the rise time"),
    "delta_p": ("m", "valve spring preload compression delta_p", "calibrated (installed load K_p delta_p)"),
    "k_seat": ("N/m", "seat contact stiffness (penalty stop)", "stiff enough for < 10 um penetration at the preload"),
    "c_seat": ("N s/m", "seat contact damping", "about 0.7 of critical for M on k_seat"),
    # --- hydraulic latch and damper (Eqs. 2.25-2.32)
    "r_cap": ("m", "radius of the cap on the piston stem (A_cap)", "chosen: latch holds the spring at a few MPa"),
    "damper_clearance": ("m", "radial clearance cap-passage: A_oil - A_cap = 2 pi r_cap clearance", "sets the seating velocity < 0.5 m/s"),
    "r_pass": ("m", "oil passage radius r_pass of Eq. (2.31)", "1.5 mm"),
    "damper_p1": ("m", "damper onset lift p_1 of Eqs. (2.31)-(2.32)", "2 mm; = 2 r_pass makes the printed law continuous"),
    "rho_oil": ("kg/m^3", "oil density", "mineral oil at 40 C, 870"),
    "cd_oil_in": ("-", "oil inflow discharge coefficient", "sharp-edged orifice 0.7"),
    "cd_oil_out": ("-", "oil outflow discharge coefficient", "sharp-edged orifice 0.7"),
    "oil_c": ("-", "exponent c of the lock law P V^c = const (2.27)", "sets the dwell swing frequency (~1 kHz)"),
    "oil_h0": ("m", "trapped oil column length at y = 0 (dead volume / A_cap)", "regularises (2.28) at y = 0; passages"),
    "p_vapour": ("Pa", "oil cavitation pressure (absolute)", "lower clamp of the oil pressure, ~2 kPa"),
    # --- level-two model (Ch. 3)
    "c_f1": ("N s/m", "level-two opening damping C_f1", "thesis Sec. 3.3.2 simulation plant: 80"),
    "c_f2": ("N s/m", "level-two closing damping C_f2", "thesis Sec. 3.3.2 simulation plant: 85"),
    "c_dwell": ("N s/m", "level-two dwell damping C_dwell", "chosen: as c_f"),
    "dt1": ("s", "solenoid 1 total delay Delta t_1", "thesis: 2-3 ms; from the level-one solenoid"),
    "dt2": ("s", "solenoid 2 total delay Delta t_2", "thesis: Delta t_1 > Delta t_2"),
    # --- exhaust valve (Ch. 4)
    "r_valve": ("m", "poppet valve head radius", "intake 34 mm, exhaust 37.5 mm head (Ford 5.4 L 3V)"),
}

#: Per parameter: unit, description, source or reasoning, valid range (a :class:`ParamInfo`).
PARAM_INFO: dict[str, ParamInfo] = {
    name: ParamInfo(*info, _CD if name.startswith("cd_") else _RANGES.get(name, _POS))
    for name, info in _INFO.items()
}

PUBLIC_FIT_NAMES = (
    "c_f",
    "cd_in",
    "cd_out",
    "alpha_p",
    "cd_in_l",
    "cd_out_l",
    "alpha_l",
    "cd_oil_in",
    "cd_oil_out",
)


class Params(eqx.Module):
    """All parameters of the level-one and level-two models (SI units; see ``PARAM_INFO``).

    Every field is a float64 scalar array, so any of them can be differentiated, vmapped
    or fitted. Build with :func:`default_params`, change with :func:`replace_params`.
    """

    p_atm: jnp.ndarray
    t_atm: jnp.ndarray
    gas_r: jnp.ndarray
    gas_k: jnp.ndarray
    sol_v: jnp.ndarray
    sol_r: jnp.ndarray
    sol_r_off: jnp.ndarray
    sol_l0: jnp.ndarray
    sol_a: jnp.ndarray
    sol_b: jnp.ndarray
    sol_gap0: jnp.ndarray
    spool_m: jnp.ndarray
    spool_c: jnp.ndarray
    spool_k: jnp.ndarray
    spool_delta: jnp.ndarray
    spool_travel: jnp.ndarray
    r1: jnp.ndarray
    r2: jnp.ndarray
    m_cr: jnp.ndarray
    c_cr: jnp.ndarray
    k_cr: jnp.ndarray
    w_max: jnp.ndarray
    m_cl: jnp.ndarray
    c_cl: jnp.ndarray
    k_cl: jnp.ndarray
    delta_cl: jnp.ndarray
    z_max: jnp.ndarray
    cup_volume: jnp.ndarray
    cup_port_area: jnp.ndarray
    r_p: jnp.ndarray
    v_dead_p: jnp.ndarray
    cd_in: jnp.ndarray
    cd_out: jnp.ndarray
    alpha_p: jnp.ndarray
    v_dead_l: jnp.ndarray
    cd_in_l: jnp.ndarray
    cd_out_l: jnp.ndarray
    alpha_l: jnp.ndarray
    mass: jnp.ndarray
    c_f: jnp.ndarray
    k_p: jnp.ndarray
    delta_p: jnp.ndarray
    k_seat: jnp.ndarray
    c_seat: jnp.ndarray
    r_cap: jnp.ndarray
    damper_clearance: jnp.ndarray
    r_pass: jnp.ndarray
    damper_p1: jnp.ndarray
    rho_oil: jnp.ndarray
    cd_oil_in: jnp.ndarray
    cd_oil_out: jnp.ndarray
    oil_c: jnp.ndarray
    oil_h0: jnp.ndarray
    p_vapour: jnp.ndarray
    c_f1: jnp.ndarray
    c_f2: jnp.ndarray
    c_dwell: jnp.ndarray
    dt1: jnp.ndarray
    dt2: jnp.ndarray
    r_valve: jnp.ndarray

    # ---- derived geometry (Eqs. 2.23, 2.31, 2.33, 2.51)
    @property
    def a_cap(self):
        """Area of the stem cap the oil acts on, m^2 (A_cap)."""
        return jnp.pi * self.r_cap**2

    @property
    def a_p(self):
        """Piston area A_p = pi r_p^2 - pi r_oil^2, m^2 (Eq. 2.23)."""
        r_oil = self.r_cap + self.damper_clearance
        return jnp.pi * (self.r_p**2 - r_oil**2)

    @property
    def a_leak(self):
        """Annular clearance A_oil - A_cap, m^2 (Eq. 2.31)."""
        r_oil = self.r_cap + self.damper_clearance
        return jnp.pi * (r_oil**2 - self.r_cap**2)

    @property
    def preload(self):
        """Installed spring load K_p delta_p, N."""
        return self.k_p * self.delta_p


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))
assert set(PARAM_NAMES) == set(PARAM_INFO), set(PARAM_NAMES) ^ set(PARAM_INFO)


def _chapter2() -> dict[str, float]:
    """The 4-valve head of chapter 2 (Sec. 2.4), calibrated to the responses of Sec. 2.4.2."""
    return dict(
        p_atm=101325.0,
        t_atm=295.0,
        gas_r=287.05,
        gas_k=1.4,
        sol_v=12.0,
        sol_r=5.0,
        sol_r_off=81.19,
        sol_l0=0.011,
        sol_a=0.5e-3,
        sol_b=20.0,
        sol_gap0=0.8e-3,
        spool_m=0.005,
        spool_c=3.0,
        spool_k=3000.0,
        spool_delta=3.0e-3,
        spool_travel=0.8e-3,
        r1=5.142e-3,
        r2=6.0e-3,
        m_cr=0.005,
        c_cr=1.5,
        k_cr=500.0,
        w_max=1.5e-3,
        m_cl=0.005,
        c_cl=1.5,
        k_cl=500.0,
        delta_cl=1.0e-3,
        z_max=1.5e-3,
        cup_volume=0.0,
        cup_port_area=2.49e-6,
        r_p=20.107e-3,
        v_dead_p=1.0e-6,
        cd_in=0.7,
        cd_out=0.8,
        alpha_p=0.9,
        v_dead_l=2.0e-6,
        cd_in_l=0.8,
        cd_out_l=0.8,
        alpha_l=0.9,
        mass=0.1,
        c_f=75.20,
        k_p=26888.0,
        delta_p=3.791e-3,
        k_seat=2.0e7,
        c_seat=2000.0,
        r_cap=5.0e-3,
        damper_clearance=20e-6,
        r_pass=1.5e-3,
        damper_p1=2.0e-3,
        rho_oil=870.0,
        cd_oil_in=0.7,
        cd_oil_out=0.7,
        oil_c=400.0,
        oil_h0=20e-3,
        p_vapour=2000.0,
        c_f1=80.0,
        c_f2=85.0,
        c_dwell=60.0,
        dt1=2.5e-3,
        dt2=2.0e-3,
        r_valve=17.0e-3,
    )


def _bench() -> dict[str, float]:
    """The 3-valve head of chapters 3-5 (80 psi air, 90 psi oil), Tables 5.1-5.3."""
    v = _chapter2()
    v.update(
        r_valve=17.0e-3,  # m: 34 mm intake head (Ford 5.4 L 3V)
        # Port-valve cups with volume (docs/MODEL.md, "Port-valve cups"): the inlet valve
        # opens only once its cup has blown down through spool 1 to 27 % of the supply's
        # gauge pressure, and closes as soon as spool 2 has refilled it to that 27 %, so
        # Delta t_1 - Delta t_2 is ~1.4 ms (Sec. 3.3.1) and the lift falls steeply with
        # the lag (Table 5.3). 1 cm^3: a 12 mm cup bore 9 mm deep with its drilling.
        # cup_port_area, delta_p and sol_r_off: experiments/calibrate_chapter2.py --preset
        # bench (least squares on Tables 5.1-5.3: 9.0, 3.2 and 8.9 mm).
        cup_volume=1.0e-6,  # m^3 (cup_port_area 2.49e-6 m^2 = C_d A of a 2.1 mm port)
        # The 3-valve head keeps a conventional-strength valve spring (30 kN/m).
        k_p=30000.0,  # N/m
        delta_p=10.14e-3,  # m (304 N installed; public lead ~350 N)
        # ohm: a slower release clamp than chapter 2's (L/R ~ 0.56 ms), so that at 5000 rpm
        # (6 ms on-time) the lift is about what it is at 1200 rpm, as Tables 5.1-5.2 show.
        sol_r_off=14.58,
    )
    return v


def _exhaust() -> dict[str, float]:
    """The exhaust valve of chapter 4 (120 psi supply, back pressure on a 37.5 mm head)."""
    v = _bench()
    v.update(
        r_valve=18.75e-3,  # m: 37.5 mm exhaust head (Ford 5.4 L 3V)
        # Calibrated (experiments/ch4_calibrate.py, least squares) to the Fig 4.19 lags
        # 3.8/4.1/4.8 ms for 6/8/10 mm at 120 psi supply, 60 psi chamber back pressure;
        # the level-two plant reaches 3.60/4.25/4.86 ms (see docs/EXHAUST.md).
        r_p=17.044e-3,  # m: actuator piston radius (air force A_p P_supply)
        k_p=16195.4,  # N/m: exhaust valve spring rate
        delta_p=4.6859e-3,  # m: spring preload compression (76 N installed)
        c_f1=74.245,  # N s/m: opening damping (thesis identified it from Fig 4.17 responses)
        c_f=74.245,  # N s/m: level-one piston damping, the same physical quantity as c_f1
        # Level-one actuator of the exhaust valve (none of these enter the level-two model):
        # experiments/calibrate_exhaust_level_one.py, 120 psi supply, 60 psi chamber.
        # Peak-and-hold driver (Sec. 5: "total solenoid delay ... below 2 ms"): the model's
        # driver is a voltage source behind a resistance, so the pull-in boost is modelled
        # as an L/R series-resistor drive: 4x the voltage behind 4x the resistance, the same
        # 2.4 A hold current (same holding force) with L/R 0.55 ms instead of 2.2 ms.
        sol_v=48.0,  # V: pull-in (peak) voltage of the peak-and-hold driver
        sol_r=20.0,  # ohm: coil plus series (hold) resistance; 48 V / 20 ohm = 2.4 A hold
        # Small, quickly vented cups: a fast cup (C_d A of a 3 mm port) keeps the inlet port
        # valve's opening delay at 2.0 ms and its shutting delay at 1.5 ms after the command
        # (Delta t_1 > Delta t_2, Sec. 3.3.1, both within Sec. 5's 2 ms); cup_volume fitted.
        cup_volume=0.39e-6,  # m^3: 0.39 cm^3 (an 8 mm bore 7.8 mm deep), least squares
        cup_port_area=5.0e-6,  # m^2: C_d A of a 3 mm spool port at C_d 0.7 (cup tau ~1 ms)
        # Supply path of the exhaust actuator: the Fig 4.19 lifts need a weaker air pulse
        # than the bench intake's (the level-one pulse with the bench's 1.5 mm port-valve
        # travel lifts 6 mm at a 2.2 ms lag); least squares, bounded to 0.2-1.5 mm, 0.55-0.85.
        w_max=0.32e-3,  # m: inlet port valve travel (curtain 2 pi r1 w = 10 mm^2)
        cd_in=0.63,  # -: chamber inlet discharge coefficient (sharp-edged port)
    )
    return v


PRESETS = {"chapter2": _chapter2, "bench": _bench, "exhaust": _exhaust}


# --------------------------------------------------------------------------- valid values


class ParamRelation(NamedTuple):
    """A relation between parameters that every valid parameter set satisfies:
    ``name`` (above or below) ``bound(values)``, e.g. ``r2 > r1``.

    ``side`` is ``"low"`` (``bound`` is a lower limit of ``name``) or ``"high"``;
    ``closed`` whether equality is allowed; ``text`` the relation as written in messages;
    ``reason`` why it holds (with the thesis equation); ``needs`` the other parameters
    ``bound`` reads.
    """

    name: str
    side: str
    closed: bool
    needs: tuple[str, ...]
    bound: object  # callable: {name: float array} -> float array
    text: str
    reason: str

    def holds(self, values: dict) -> np.ndarray:
        """Whether the relation holds for ``values`` (float arrays; elementwise)."""
        x, b = values[self.name], self.bound(values)
        if self.side == "low":
            return x >= b if self.closed else x > b
        return x <= b if self.closed else x < b


#: The relations between parameters checked beside the ranges (docs/MODEL.md, "Parameters").
PARAM_RELATIONS: tuple[ParamRelation, ...] = (
    ParamRelation("r2", "low", False, ("r1",), lambda v: v["r1"], "r2 > r1",
                  "the port valves' annulus pi (r2^2 - r1^2) of Eqs. (2.33)-(2.34)"),
    ParamRelation("r_p", "low", False, ("r_cap", "damper_clearance"),
                  lambda v: v["r_cap"] + v["damper_clearance"], "r_p > r_cap + damper_clearance",
                  "a positive piston area A_p, Eq. (2.23)"),
    ParamRelation("spool_travel", "high", True, ("sol_gap0",), lambda v: v["sol_gap0"],
                  "spool_travel <= sol_gap0", "the armature cannot pass its pole face, Eq. (2.55)"),
    ParamRelation("alpha_p", "low", True, ("gas_k",), lambda v: 1.0 / v["gas_k"],
                  "alpha_p >= 1/gas_k", "the isothermal limit of Eq. (2.20)"),
    ParamRelation("alpha_l", "low", True, ("gas_k",), lambda v: 1.0 / v["gas_k"],
                  "alpha_l >= 1/gas_k", "the isothermal limit of Eq. (2.48)"),
)

# Parameter sets found valid (every leaf concrete, in range, every relation holding),
# by id; a Params is immutable, and an entry goes when its Params is collected.
_VALID: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def _concrete(x):
    """``x`` as a float (a scalar) or a float64 NumPy array, or ``None`` where it is traced
    (jit, grad, vmap)."""
    if isinstance(x, float):
        return x
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        v = np.asarray(x, dtype=np.float64)
    except (TypeError, jax.errors.ConcretizationTypeError,
            jax.errors.TracerArrayConversionError):
        return None
    return float(v) if v.ndim == 0 else v


def _in_range(rng: ParamRange, f: float) -> bool:
    """Whether the float ``f`` lies in ``rng`` (False for NaN)."""
    above = f >= rng.low if rng.low_closed else f > rng.low
    return above and (f <= rng.high if rng.high_closed else f < rng.high)


def _show(name: str, v: np.ndarray) -> str:
    """``name = value unit`` of a scalar, or of the first element of an array shown."""
    unit = PARAM_INFO[name].unit
    return f"{name} = {float(v):.6g}" + ("" if unit == "-" else f" {unit}")


def _first_bad(ok: np.ndarray) -> tuple:
    """The index of the first False of a bool array (``()`` for a scalar)."""
    return () if ok.ndim == 0 else tuple(int(i[0]) for i in np.nonzero(~ok))


def _range_error(name: str, v, where: str) -> str | None:
    """The one-line message if the concrete value(s) ``v`` of ``name`` are out of range."""
    rng = PARAM_INFO[name].range
    if isinstance(v, float) and _in_range(rng, v):
        return None
    v = np.asarray(v)
    finite = np.isfinite(v)
    if not finite.all():
        idx = _first_bad(finite)
        label = name + (f"[{', '.join(map(str, idx))}]" if idx else "")
        return f"{where}: {label} = {float(v[idx])!r} is not finite"
    if rng.contains(v):
        return None
    lo = v >= rng.low if rng.low_closed else v > rng.low
    hi = v <= rng.high if rng.high_closed else v < rng.high
    idx = _first_bad(np.asarray(lo & hi))
    shown = _show(name, v[idx])
    if idx:
        shown = shown.replace(f"{name} =", f"{name}[{', '.join(map(str, idx))}] =", 1)
    return f"{where}: {shown} is outside its range {rng.describe()}"


def _relation_error(rel: ParamRelation, values: dict, where: str) -> str | None:
    """The one-line message if a relation fails for the concrete ``values``."""
    ok = np.asarray(rel.holds(values))
    if ok.all():
        return None
    idx = _first_bad(ok)
    shown = ", ".join(_show(n, np.broadcast_to(values[n], ok.shape)[idx])
                      for n in (rel.name, *rel.needs))
    at = f" (point {', '.join(map(str, idx))})" if idx else ""
    return f"{where}: {rel.text} does not hold: {shown}{at} ({rel.reason})"


def check_param_value(name: str, value, where: str = "parameters") -> None:
    """Raise :class:`epvajax.EpvaError` if the concrete ``value`` of ``name`` is outside its
    range (:data:`PARAM_INFO`) or not finite; a traced value passes.

    The message is one line: ``"<where>: c_f = -3 N s/m is outside its range (0, inf)"``.
    """
    _check_name(name)
    v = _concrete(value)
    if v is not None:
        msg = _range_error(name, v, where)
        if msg is not None:
            raise EpvaError(msg)


def check_params(params: Params, where: str = "parameters", names=None) -> Params:
    """Check that a parameter set is physically valid; returns ``params`` unchanged.

    Every concrete leaf (or the leaves ``names``) must be finite and inside its range
    (:data:`PARAM_INFO`), and every relation of :data:`PARAM_RELATIONS` whose parameters
    are all concrete (and, with ``names``, that involves one of them) must hold. Traced
    leaves (under ``jax.jit``, ``jax.grad``, ``jax.vmap``) are skipped, so the check never
    breaks a transformation; leaves with a batch axis are checked element by element.

    **Raises:** :class:`epvajax.EpvaError`, one line naming ``where``, the parameter, its
    value and its range, e.g. ``"simulate: c_f = -3 N s/m is outside its range (0, inf)"``.
    """
    if names is None and _VALID.get(id(params)) is params:
        return params
    todo = PARAM_NAMES if names is None else tuple(names)
    leaves = vars(params)  # the fields, without equinox's attribute machinery (fast)
    values = {}
    for name in todo:
        v = _concrete(leaves[name])
        if v is not None:
            msg = _range_error(name, v, where)
            if msg is not None:
                raise EpvaError(msg)
            values[name] = v
    all_concrete = len(values) == len(todo)
    for rel in PARAM_RELATIONS:
        involved = (rel.name, *rel.needs)
        if names is not None and not any(n in values for n in involved):
            continue
        for n in involved:
            if n not in values:
                values[n] = _concrete(leaves[n])
        if any(values[n] is None for n in involved):
            all_concrete = False
            continue
        msg = _relation_error(rel, values, where)
        if msg is not None:
            raise EpvaError(msg)
    if names is None and all_concrete:
        _VALID[id(params)] = params
    return params


def param_range(name: str, params: Params | None = None) -> ParamRange:
    """The valid range of ``name``: its :data:`PARAM_INFO` range, narrowed by the
    :data:`PARAM_RELATIONS` bounding it where ``params`` gives the other parameters
    (e.g. ``alpha_p`` in ``[1/gas_k, 1]``)."""
    _check_name(name)
    rng = PARAM_INFO[name].range
    if params is None:
        return rng
    for rel in PARAM_RELATIONS:
        if rel.name != name:
            continue
        vals = {n: _concrete(getattr(params, n)) for n in rel.needs}
        if not all(isinstance(v, float) for v in vals.values()):  # traced or batched
            continue
        b = float(rel.bound(vals))
        if rel.side == "low" and b >= rng.low:
            rng = rng._replace(low=b, low_closed=rel.closed)
        elif rel.side == "high" and b <= rng.high:
            rng = rng._replace(high=b, high_closed=rel.closed)
    return rng


_VALID_PRESETS: set[str] = set()  # presets whose values passed check_params


def _as_params(values: dict[str, float]) -> Params:
    return Params(**{k: jnp.asarray(float(v), dtype=jnp.float64) for k, v in values.items()})


def default_params(preset: str = "chapter2") -> Params:
    """The default parameters of a named preset.

    **Arguments:**

    - `preset`: ``"chapter2"`` (the 4-valve head of chapter 2, the default), ``"bench"``
      (the 3-valve head of chapters 3-5) or ``"exhaust"`` (chapter 4).

    **Returns:** a :class:`Params` pytree of float64 scalars (inside every range).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    params = _as_params(PRESETS[preset]())
    if preset in _VALID_PRESETS:  # the same values as the first time: known valid
        _VALID[id(params)] = params
        return params
    check_params(params, f"preset {preset!r}")
    _VALID_PRESETS.add(preset)
    return params


def _check_name(name: str) -> None:
    if name not in PARAM_INFO:
        raise ValueError(
            f"unknown parameter {name!r}; valid names: {', '.join(sorted(PARAM_NAMES))}"
        )


def replace_params(params: Params, **values) -> Params:
    """A copy of ``params`` with the named fields replaced (values in SI units).

    Values may be Python floats or JAX arrays (so this works under ``jax.grad``).
    An unknown name raises ``ValueError`` listing the valid names; a concrete value
    outside its range, or one that breaks a relation (:func:`check_params`), raises
    :class:`epvajax.EpvaError` (traced values are not checked).
    """
    for name in values:
        _check_name(name)
    names = list(values)
    new = eqx.tree_at(
        lambda p: [getattr(p, n) for n in names],
        params,
        [jnp.asarray(values[n], dtype=jnp.float64) for n in names],
    )
    check_params(new, "replace_params", names)
    if _VALID.get(id(params)) is params and all(_concrete(values[n]) is not None
                                                 for n in names):
        _VALID[id(new)] = new
    return new


def get_param(params: Params, name: str):
    """The value of the named parameter (SI units)."""
    _check_name(name)
    return getattr(params, name)


def params_to_dict(params: Params) -> dict[str, float]:
    """Plain-float dict of all parameters (for JSON output)."""
    return {n: float(getattr(params, n)) for n in PARAM_NAMES}


def params_from_dict(values: dict, base: Params | None = None, where: str = "parameters") -> Params:
    """Parameters from a dict of name -> SI value, on top of ``base`` (default chapter2).

    Unknown names, values that are not numbers, non-finite values, values outside their
    range and broken relations raise ``ValueError`` (:class:`epvajax.EpvaError`) naming
    them and ``where``.
    """
    base = default_params() if base is None else base
    clean = {}
    for k, v in values.items():
        if k not in PARAM_INFO:
            raise EpvaError(f"{where}: unknown parameter {k!r}")
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise EpvaError(f"{where}: parameter {k!r} is not a number: {v!r}") from None
        check_param_value(k, f, where)
        clean[k] = f
    if not clean:
        return base
    new = eqx.tree_at(lambda p: [getattr(p, n) for n in clean], base,
                      [jnp.asarray(v, dtype=jnp.float64) for v in clean.values()])
    return check_params(new, where)

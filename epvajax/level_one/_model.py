"""The level-one EPVA model of chapter 2: one vector field, Eqs. (2.1)-(2.55).

State (flat float64 vector, SI, absolute pressures); the index constants below name each
entry:

====  ===========  ====================================================  ========
 idx   name         meaning                                               unit
====  ===========  ====================================================  ========
  0    i1           solenoid 1 current, Eq. (2.54)                        A
  1    i2           solenoid 2 current                                    A
  2    x1           spool 1 position (armature travel), Eq. (2.53)        m
  3    v1           spool 1 velocity                                      m/s
  4    x2           spool 2 position                                      m
  5    v2           spool 2 velocity                                      m/s
  6    w            inlet port valve opening, Eq. (2.33)                  m
  7    wd           inlet port valve velocity                             m/s
  8    z            outlet port valve opening, Eq. (2.51)                 m
  9    zd           outlet port valve velocity                            m/s
 10    p_p          chamber pressure, Eq. (2.20)                          Pa
 11    m_p          chamber air mass, Eq. (2.22) (as mass, not density)   kg
 12    p_l          outlet-valve control-volume pressure, Eq. (2.48)      Pa
 13    m_l          outlet-valve control-volume air mass, Eq. (2.50)      kg
 14    y            valve lift (piston displacement from the seat)        m
 15    yd           valve velocity                                        m/s
 16    y_lock       latch lock position (memory of the check valve)       m
 17    m_in         cumulative air mass drawn from the supply             kg
 18    p_cup_r      inlet port valve cup pressure (P_cupR), Sec. 2.2      Pa
 19    p_cup_l      outlet port valve cup pressure (P_cupL), Sec. 2.2     Pa
====  ===========  ====================================================  ========

The two cup pressures are states only where ``cup_volume > 0`` (the ``bench`` preset):
each cup is an isothermal air volume behind its port valve, filled from the supply and
vented to the atmosphere through the spool ports (``cup_rates``). With ``cup_volume = 0``
(the ``chapter2`` preset) they are frozen and the cups follow the spools instantly, as
the stage descriptions of Sec. 2.2 have it (the V -> 0 limit of the same model).

The only discontinuities in time are the solenoid command edges (known times, handed to
the step-size controller as jump times); everything else is continuous in the state. The
latch's memory (the lift at which the oil was trapped) is the state ``y_lock``, not a
state event. Where this departs from the printed equations, ``docs/MODEL.md`` says why.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._flow import mass_flow
from .._operating import Drive
from .._params import Params

(I1, I2, X1, V1, X2, V2, W, WD, Z, ZD, P_P, M_P, P_L, M_L, Y, YD, Y_LOCK, M_IN, P_CR,
 P_CL) = range(20)  # fmt: skip
N_STATES = 20
STATE_NAMES = (
    "i1", "i2", "x1", "v1", "x2", "v2", "w", "wd", "z", "zd",
    "p_p", "m_p", "p_l", "m_l", "y", "yd", "y_lock", "m_in", "p_cup_r", "p_cup_l",
)  # fmt: skip
LIFT_INDEX = Y
VELOCITY_INDEX = YD
#: Position of each state in the state vector, by its name in ``STATE_NAMES``.
STATE_INDEX = {name: k for k, name in enumerate(STATE_NAMES)}

#: Typical magnitude of each state; the integrator works on state / STATE_SCALE so that
#: one relative and absolute tolerance serve every component.
STATE_SCALE = np.array(
    [1.0, 1.0, 1e-3, 1.0, 1e-3, 1.0, 1e-3, 1.0, 1e-3, 1.0, 1e5, 1e-5, 1e5, 1e-6, 1e-3, 1.0,
     1e-3, 1e-5, 1e5, 1e5]
)  # fmt: skip

# Contact model of the travel limits of the spools and port valves (not fitted): a stiff
# spring-damper acting past the stop; the damping is 0.7 of critical for the moving part.
# 5e5 N/m: penetration ~20 um for a spool on its preload, ~0.1 mm for a port valve under
# the largest pressure force (60 N at 80 psi, 7 % of its travel), and 22 % fewer solver
# steps than 2e6 N/m with lifts unchanged to 0.01 mm (the explicit solver's step at rest
# is bounded by these contacts' frequency).
STOP_STIFFNESS = 5.0e5  # N/m
STOP_ZETA = 0.7  # -
CONTACT_WIDTH = 1.0e-6  # m, smoothing width of the contact onset
#: Width of the latch's lock-tracking switch (m); see ``_lock_rate``.
LOCK_WIDTH = 10e-6
#: Time constant with which the lock position follows the lift once released (s).
LOCK_RELAX = 0.2e-3
#: Opening over which the outlet valve's face goes from cylinder to volume pressure (m).
FACE_BLEND = 50e-6
#: Upper bound of the lock-law pressure ratio (keeps (2.28) finite far from lock).
MAX_LOCK_RATIO = 1.0e3


def commands(t, drive: Drive):
    """Solenoid commands (0 or 1) at time t: solenoid 1 on over [0, on), solenoid 2 over
    [lag, lag + on), repeating every period (Fig 2.6, Sec. 3.3.1)."""
    tau = jnp.mod(t, drive.period)
    c1 = (tau < drive.on_time).astype(jnp.float64)
    c2 = ((tau >= drive.lag) & (tau < drive.lag + drive.on_time)).astype(jnp.float64)
    return c1, c2


def _smoothstep(s):
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _contact(pen, pen_rate, k, c):
    """Penalty contact force (>= 0) for a penetration ``pen`` (m) growing at ``pen_rate``.

    A spring on the penetration plus a damper switched on over the first CONTACT_WIDTH of
    penetration (so the force is continuous at first touch); never pulls (the force is
    clipped at zero when the parts separate fast). Piecewise linear on purpose: no
    transcendental functions in the hottest part of the vector field.
    """
    on = jnp.clip(pen / CONTACT_WIDTH, 0.0, 1.0)
    f = k * jnp.maximum(pen, 0.0) + c * pen_rate * on
    return jnp.maximum(f, 0.0)


def _travel_stops(q, qd, q_max, m):
    """Contact forces of the limits 0 <= q <= q_max (positive pushes q up)."""
    c = 2.0 * STOP_ZETA * jnp.sqrt(STOP_STIFFNESS * m)
    low = _contact(-q, -qd, STOP_STIFFNESS, c)
    high = _contact(q - q_max, qd, STOP_STIFFNESS, c)
    return low - high


def solenoid(i, x, v, cmd, p: Params):
    """Solenoid circuit (2.54) with position-dependent inductance, and force (2.55).

    The force law of (2.55) without its misprinted leading ``L`` is
    ``F = b i^2 / (1 + g/a)`` with ``g = gap0 - x`` the armature's air gap (the force grows
    as the gap closes). The inductance consistent with it by co-energy,
    ``F = (1/2) i^2 dL/dx``, is ``L(x) = L0 + 2 a b ln((1 + gap0/a) / (1 + g/a))``, and the
    circuit is ``V = R i + d(L i)/dt = R i + L di/dt + i (dL/dx) v``: the back-EMF of the
    moving armature makes the two-step current rise the thesis uses to detect the delays
    (Sec. 3.2.3). While off, the driver's clamp adds ``sol_r_off`` to the circuit.

    Returns ``(di/dt, force)``.
    """
    xc = jnp.clip(x, 0.0, p.sol_gap0)
    gap = p.sol_gap0 - xc
    den = 1.0 + gap / p.sol_a
    ind = p.sol_l0 + 2.0 * p.sol_a * p.sol_b * jnp.log((1.0 + p.sol_gap0 / p.sol_a) / den)
    dldx = 2.0 * p.sol_b / den
    volts = p.sol_v * cmd
    r_tot = p.sol_r + (1.0 - cmd) * p.sol_r_off
    didt = (volts - r_tot * i - i * dldx * v) / ind
    force = p.sol_b * i * i / den
    return didt, force


def spool_accel(x, v, force, p: Params):
    """Spool valve, Eq. (2.53), with its travel limits 0 <= x <= x_0 as stiff stops."""
    f = force - p.spool_c * v - p.spool_k * (x + p.spool_delta)
    f = f + _travel_stops(x, v, p.spool_travel, p.spool_m)
    return f / p.spool_m


def damper_area(y, p: Params):
    """Oil flow area of the latch/damper, Eqs. (2.31)-(2.32), m^2.

    ``A = A_leak + 2 pi r_pass^2 min(1, (y / p_1)^2)``: the printed law
    ``2 pi (y/2)^2`` below ``p_1`` joins ``2 pi r_pass^2`` above it only if
    ``p_1 = 2 r_pass``; this form is continuous for any ``p_1`` and equals the print when
    ``p_1 = 2 r_pass``. ``A_leak = A_oil - A_cap`` is the cap's annular clearance.
    """
    yy = jnp.maximum(y, 0.0) / p.damper_p1
    return p.a_leak + 2.0 * jnp.pi * p.r_pass**2 * jnp.minimum(yy * yy, 1.0)


def oil_pressure(y, yd, y_lock, s1, p_oil_supply, p: Params):
    """Oil pressure on the stem cap (absolute, Pa), Eqs. (2.25)-(2.30).

    - Check valve S1 released (``s1 = 0``): incompressible flow both ways through the
      damper area, (2.26) filling and (2.30) emptying:
      ``P = P_os - rho sgn(ydot) (A_cap ydot / (C_d A))^2``.
    - S1 holding (``s1 = 1``): the check valve lets oil in (2.26) but not out; below the
      lock position the trapped oil obeys the lock law (2.27)-(2.28),
      ``P = P_os ((h0 + y_lock) / (h0 + y))^c``, where ``h0`` is the trapped column at
      y = 0 (the print's ``y_i^c / y^c`` is singular at y = 0 and has no dead volume). The
      valve is whichever of the two is higher (the check valve opens when the passage
      pressure drops below the supply side's).
    - The pressure never drops below the oil's cavitation pressure.
    """
    area = damper_area(y, p)
    q = p.a_cap * yd
    cd = jnp.where(yd > 0.0, p.cd_oil_in, p.cd_oil_out)
    dp_free = p.rho_oil * (q / (cd * area)) ** 2
    p_free = p_oil_supply - jnp.sign(yd) * dp_free
    q_in = p.a_cap * jnp.maximum(yd, 0.0)
    p_fill = p_oil_supply - p.rho_oil * (q_in / (p.cd_oil_in * area)) ** 2
    log_ratio = jnp.log((p.oil_h0 + y_lock) / (p.oil_h0 + y))
    log_ratio = jnp.minimum(p.oil_c * log_ratio, jnp.log(MAX_LOCK_RATIO))
    p_lock = p_oil_supply * jnp.exp(log_ratio)
    p_latch = jnp.maximum(p_lock, p_fill)
    p_oil = s1 * p_latch + (1.0 - s1) * p_free
    return jnp.maximum(p_oil, p.p_vapour)


def _lock_rate(y, yd, y_lock, s1):
    """d(y_lock)/dt: while S1 holds, the lock position follows the lift upwards (oil
    flows in) and stays where the lift turns back (oil trapped); once released it relaxes
    to the lift with time constant LOCK_RELAX."""
    follow = jax.nn.sigmoid((y - y_lock) / LOCK_WIDTH)
    held = jnp.maximum(yd, 0.0) * follow
    free = yd + (y - y_lock) / LOCK_RELAX
    return s1 * held + (1.0 - s1) * free


def observe(t, y, p: Params, drive: Drive, cmds=None):
    """Algebraic quantities at a state: commands, spool fractions, oil and cup pressures.

    ``cmds``, when given, is the pair (c1, c2) of solenoid commands to use instead of
    ``commands(t, drive)`` (a solver that knows which segment between edges it is in).
    """
    c1, c2 = commands(t, drive) if cmds is None else cmds
    s1 = _smoothstep(y[X1] / p.spool_travel)
    s2 = _smoothstep(y[X2] / p.spool_travel)
    p_oil = oil_pressure(y[Y], y[YD], y[Y_LOCK], s1, drive.oil, p)
    # Cups that follow the spools instantly (Sec. 2.2; cup_volume = 0), else the states
    on = p.cup_volume > 0.0
    p_cup_l = jnp.where(on, y[P_CL], p.p_atm + s1 * (drive.supply - p.p_atm))
    p_cup_r = jnp.where(on, y[P_CR], drive.supply - s1 * (1.0 - s2) * (drive.supply - p.p_atm))
    return dict(c1=c1, c2=c2, s1=s1, s2=s2, p_oil=p_oil, p_cup_l=p_cup_l, p_cup_r=p_cup_r)


def cup_rates(y, s1, s2, p: Params, drive: Drive):
    """Pressure rates of the two port-valve cups and the supply air they draw (Sec. 2.2).

    Each cup is an air volume behind its port valve, joined to the supply and to the
    atmosphere through spool ports of effective area ``cup_port_area`` (C_d A), isothermal
    at ``t_atm`` (small volume, large wall area), with the orifice law (2.7)-(2.9):

    ``V dP/dt = R T (mdot_fill - mdot_vent) + P A_c qdot``,
    ``V = cup_volume + A_c (q_max - q)`` (the valve moves into its cup as it opens).

    The spools set the open fraction of each path, as the stage descriptions say:

    - inlet cup (P_cupR): fed through spool 1 at rest or through spool 2 when it is
      energised (check valve S2 then shuts the vent), vented through spool 1 when it is
      energised: ``fill = 1 - s1 (1 - s2)``, ``vent = s1 (1 - s2)``;
    - outlet cup (P_cupL): fed through spool 1 energised, vented through it at rest:
      ``fill = s1``, ``vent = 1 - s1``.

    The asymmetry Delta t_1 > Delta t_2 of Sec. 3.3.1 follows: to open, the inlet valve
    waits until its cup gauge pressure has fallen below ``1 - (r1/r2)^2`` of the supply's
    (27 % for r1 = 5.1 mm, r2 = 6 mm), a blow-down through the vent; to close, the cup
    only has to fill back to that 27 % from the supply, a short choked charge. With
    ``cup_volume = 0`` the rates are zero (the states are unused; ``observe`` then uses the
    instantaneous cup pressures).

    Returns ``(dP_cupR/dt, dP_cupL/dt, supply mass flow into the cups)``.
    """
    k, rg, pa, ta = p.gas_k, p.gas_r, p.p_atm, p.t_atm
    on = p.cup_volume > 0.0
    a_c = jnp.pi * p.r2**2
    area = p.cup_port_area
    vent_r = s1 * (1.0 - s2)
    fill_r, _ = mass_flow(area * (1.0 - vent_r), drive.supply, ta, y[P_CR], ta, k, rg)
    out_r, _ = mass_flow(area * vent_r, y[P_CR], ta, pa, ta, k, rg)
    fill_l, _ = mass_flow(area * s1, drive.supply, ta, y[P_CL], ta, k, rg)
    out_l, _ = mass_flow(area * (1.0 - s1), y[P_CL], ta, pa, ta, k, rg)
    vol = jnp.where(on, p.cup_volume, 1.0)  # double-where: no division by a zero volume
    v_r = vol + a_c * (p.w_max - y[W])
    v_l = vol + a_c * (p.z_max - y[Z])
    dp_r = (rg * ta * (fill_r - out_r) + y[P_CR] * a_c * y[WD]) / v_r
    dp_l = (rg * ta * (fill_l - out_l) + y[P_CL] * a_c * y[ZD]) / v_l
    zero = jnp.zeros_like(dp_r)
    return (jnp.where(on, dp_r, zero), jnp.where(on, dp_l, zero),
            jnp.where(on, fill_r + fill_l, zero))  # fmt: skip


def level_one_derivatives(t, y, params: Params, drive: Drive, f_ext=0.0, cmds=None):
    """The level-one vector field dy/dt (SI units), Eqs. (2.1)-(2.55), as one vector.

    The stacked form of :func:`level_one_terms` (same arguments); returns shape (20,).
    """
    return jnp.stack(level_one_terms(t, y, params, drive, f_ext, cmds))


def level_one_terms(t, y, params: Params, drive: Drive, f_ext=0.0, cmds=None):
    """The level-one vector field dy/dt (SI units), Eqs. (2.1)-(2.55), term by term.

    **Arguments:**

    - `t`: time, s (the commands repeat every ``drive.period``).
    - `y`: the state, indexable by the constants above: a vector of shape (20,) or a
      tuple of 20 scalars (the batched solver passes a tuple, one array per component,
      so that no intermediate of the field is larger than a few bytes per lane).
    - `params`: :class:`epvajax.Params`.
    - `drive`: :class:`epvajax.Drive` (absolute supply and oil pressures, timing).
    - `f_ext`: extra force on the valve, N, positive opening (e.g. minus the cylinder
      back-pressure force of an exhaust valve, Eq. 4.1).
    - `cmds`: optional (c1, c2) solenoid commands overriding ``commands(t, drive)``; used by
      the time-scaled solve, which knows the segment between two edges it integrates.

    **Returns:** the 20 components of dy/dt, as a tuple in state order.
    """
    p = params
    obs = observe(t, y, p, drive, cmds)
    c1, c2, s1 = obs["c1"], obs["c2"], obs["s1"]

    # Solenoids and spools, Eqs. (2.53)-(2.55)
    di1, f1 = solenoid(y[I1], y[X1], y[V1], c1, p)
    di2, f2 = solenoid(y[I2], y[X2], y[V2], c2, p)
    a1 = spool_accel(y[X1], y[V1], f1, p)
    a2 = spool_accel(y[X2], y[V2], f2, p)

    (dp_p, dm_p, dp_l, dm_l, md_in), (a_cl, a_face) = _gas_rates(y, p, drive)
    f_w, f_z = _port_valve_forces(y, obs, p, drive, a_cl, a_face)
    f_y = _piston_force(y, obs, p, f_ext)
    dlock = _lock_rate(y[Y], y[YD], y[Y_LOCK], s1)
    dp_cup_r, dp_cup_l, md_cups = cup_rates(y, s1, obs["s2"], p, drive)

    return (
        di1, di2, y[V1], a1, y[V2], a2,
        y[WD], f_w / p.m_cr, y[ZD], f_z / p.m_cl,
        dp_p, dm_p, dp_l, dm_l,
        y[YD], f_y / p.mass, dlock, md_in + md_cups, dp_cup_r, dp_cup_l,
    )  # fmt: skip


def _gas_rates(y, p, drive):
    """The chamber's and the outlet volume's pressure and mass rates.

    Gas temperatures from the ideal gas law, curtain flow areas of the port valves capped
    at the port (Eqs. 2.10, 2.15, 2.45), the mass flows supply -> chamber -> volume ->
    atmosphere (2.7)-(2.16), (2.39)-(2.47), and the energy (2.20), (2.48) and mass (2.22),
    (2.50) balances with dead volumes.

    Returns ``((dP_p, dm_p, dP_L, dm_L, supply mass flow), (A_cl, A_face))``, SI, the two
    areas (cup and port face, m^2) for the valve forces.
    """
    k, rg, pa, ta = p.gas_k, p.gas_r, p.p_atm, p.t_atm
    v_p = p.v_dead_p + p.a_p * y[Y]
    vdot_p = p.a_p * y[YD]
    t_p = y[P_P] * v_p / (y[M_P] * rg)
    a_cl = jnp.pi * p.r2**2
    a_face = jnp.pi * p.r1**2
    v_l = p.v_dead_l + a_cl * y[Z]
    vdot_l = a_cl * y[ZD]
    t_l = y[P_L] * v_l / (y[M_L] * rg)

    a_in = jnp.minimum(2.0 * jnp.pi * p.r1 * jnp.maximum(y[W], 0.0), a_face)
    a_out = jnp.minimum(2.0 * jnp.pi * p.r1 * jnp.maximum(y[Z], 0.0), a_face)
    a_exh = 2.0 * jnp.pi * p.r1 * jnp.maximum(y[Z], 0.0)

    md_in, t_up_in = mass_flow(p.cd_in * a_in, drive.supply, ta, y[P_P], t_p, k, rg)
    cd_valve = jnp.where(y[P_P] >= y[P_L], p.cd_out, p.cd_in_l)
    md_out, t_up_out = mass_flow(cd_valve * a_out, y[P_P], t_p, y[P_L], t_l, k, rg)
    md_exh, t_up_exh = mass_flow(p.cd_out_l * a_exh, y[P_L], t_l, pa, ta, k, rg)

    dp_p = (
        k * rg * (t_up_in * md_in - t_up_out * md_out) - p.alpha_p * k * y[P_P] * vdot_p
    ) / v_p
    dm_p = md_in - md_out
    dp_l = (
        k * rg * (t_up_out * md_out - t_up_exh * md_exh) - p.alpha_l * k * y[P_L] * vdot_l
    ) / v_l
    dm_l = md_out - md_exh
    return (dp_p, dm_p, dp_l, dm_l, md_in), (a_cl, a_face)


def _port_valve_forces(y, obs, p, drive, a_cl, a_face):
    """Net forces on the inlet (2.33)-(2.34) and outlet (2.51)-(2.52) port valves, N.

    The inlet valve: supply on the annulus A_inlet, cup pressure behind. The outlet valve:
    its face sees the chamber while shut, the volume open (blended over ``FACE_BLEND``).
    Returns ``(F_w, F_z)``.
    """
    pa = p.p_atm
    f_w = (
        (drive.supply - pa) * (a_cl - a_face)
        - (obs["p_cup_r"] - pa) * a_cl
        - p.c_cr * y[WD]
        - p.k_cr * y[W]
        + _travel_stops(y[W], y[WD], p.w_max, p.m_cr)
    )
    seated = 1.0 - _smoothstep(y[Z] / FACE_BLEND)
    p_face = y[P_L] + seated * (y[P_P] - y[P_L])
    f_z = (
        (p_face - pa) * a_face
        - (obs["p_cup_l"] - pa) * a_cl
        - p.c_cl * y[ZD]
        - p.k_cl * (y[Z] + p.delta_cl)
        + _travel_stops(y[Z], y[ZD], p.z_max, p.m_cl)
    )
    return f_w, f_z


def _piston_force(y, obs, p, f_ext):
    """Net force on the piston and valve (2.23)-(2.24), N, the seat as a stiff stop."""
    pa = p.p_atm
    return (
        (y[P_P] - pa) * p.a_p
        + (obs["p_oil"] - pa) * p.a_cap
        - p.c_f * y[YD]
        - p.k_p * (y[Y] + p.delta_p)
        + _contact(-y[Y], -y[YD], p.k_seat, p.c_seat)
        + f_ext
    )


def rest_state(params: Params, drive: Drive):
    """The actuator at rest: solenoids off, valves shut, chambers at ambient pressure,
    the valve pressed on its seat by the spring preload less the oil force; the inlet
    valve's cup at supply pressure, the outlet valve's at ambient (spool 1 at rest)."""
    p = params
    rg, pa, ta = p.gas_r, p.p_atm, p.t_atm
    seat_force = p.k_p * p.delta_p - (drive.oil - pa) * p.a_cap
    y_seat = -jnp.maximum(seat_force, 0.0) / p.k_seat
    m_p = pa * p.v_dead_p / (rg * ta)
    m_l = pa * p.v_dead_l / (rg * ta)
    zero = jnp.zeros(())
    return jnp.stack(
        [zero, zero, zero, zero, zero, zero, zero, zero, zero, zero,
         pa + zero, m_p + zero, pa + zero, m_l + zero, y_seat, zero, y_seat, zero,
         drive.supply + zero, pa + zero]
    )  # fmt: skip

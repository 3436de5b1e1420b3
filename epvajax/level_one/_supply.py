"""The shared air supply of the 3-valve head (thesis Sec. 5.2.1, L1552; L1783).

Two intake actuators and one exhaust actuator of one cylinder draw on one air supply:
a regulator fills a plenum (the supply manifold of the actuator cylinder, L1783), and a
line joins the plenum to each actuator's supply port, a small volume (hose and gallery)
that is the supply pressure the actuator sees (``Drive.supply`` of the single-actuator
model). The head is one solve: 3 x 20 actuator states and :data:`N_SUPPLY` supply states.

Supply state, SI, after the actuators' 60 (``HEAD_INDEX``):

====  ============  =====================================================  =====
 idx   name          meaning                                                unit
====  ============  =====================================================  =====
  0    m_plenum      plenum air mass                                        kg
  1    a_reg         regulator's opening (C_d A; < 0 venting)               m^2
  2-4  m_port_k      air mass in the supply port of actuator k              kg
  5    m_reg         cumulative net mass the regulator let in               kg
====  ============  =====================================================  =====

**Isothermal** plenum and ports at ``t_atm``: ``P = m R T / V``. The air enters at the line
temperature and the recovery that matters for the loop takes several cycles (tens of ms
to 100 ms), over which a metal manifold holds its air near the wall temperature; the one
compression the plenum sees inside a cycle (a dip of a few psi) is then at most k = 1.4
times deeper adiabatic than isothermal (docs/MODEL.md, "Shared supply of the head").

Equations (``supply_rates``), with ``w_k`` the supply mass flow drawn by actuator k (the
rate of its state 17, ``m_in``):

- regulator (relieving), first order on a proportional opening:
  ``tau_r da/dt = A_r clip((P_set - P_t)/band, -1, 1) - a``; net inflow
  ``mdot_r = mass_flow(max(a, 0), P_up -> P_t) - mass_flow(max(-a, 0), P_t -> P_atm)``
  (Eqs. 2.7-2.9; a negative opening vents the plenum above its set point);
- plenum: ``dm_t/dt = mdot_r - sum_k mdot_line,k``,
  ``mdot_line,k = mass_flow(A_line, P_t -> P_k)``;
- ports: ``dm_k/dt = mdot_line,k - w_k``.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._operating import Drive
from .._params import Params
from ..units import P_ATM, PSI
from ._flow import mass_flow
from ._model import LIFT_INDEX, M_IN, N_STATES, STATE_SCALE, level_one_derivatives, rest_state

#: Actuators of the head (two intake valves, one exhaust valve; L1552).
N_ACTUATORS = 3
#: Supply states after the actuators' (module doc).
N_SUPPLY = 6
#: Size of the head's state vector.
N_HEAD = N_ACTUATORS * N_STATES + N_SUPPLY
#: Position of each supply state in the head's state vector.
HEAD_INDEX = dict(m_plenum=60, a_reg=61, m_port=(62, 63, 64), m_reg=65)
#: Crank angle from the exhaust solenoid-1 command to the intake's, deg (our timing: the
#: exhaust opens about 180 crank deg before the intake, a 720 deg engine cycle).
EXHAUST_LEAD_DEG = 180.0


class Supply(eqx.Module):
    """The supply of the head, SI (absolute pressures). Defaults: a bench of the kind the
    thesis describes; it gives no value, so each has a reason (docs/MODEL.md).

    - `volume`: plenum volume, m^3 (0.5 L, a manifold gallery with a small tank; not
      calibrated: docs/RESULTS.md shows 0.1 L and 1000 L beside it).
    - `set_point`: regulator set point, Pa abs (80 psig, the intake tests, Tables 5.1-5.7).
    - `upstream`: pressure ahead of the regulator, Pa abs (120 psig: the bench's compressor
      also ran the 120 psi tests of Sec. 4.6).
    - `band`: regulator droop from shut to full open, Pa (5 psi, a general-purpose
      diaphragm regulator).
    - `reg_area`: regulator's C_d A at full open, m^2 (18 mm^2, a Cv 1 regulator).
    - `reg_tau`: regulator's time constant, s (2 ms, diaphragm and poppet).
    - `line_area`: C_d A of each line plenum -> port, m^2 (10 mm bore at C_d 0.8, 63 mm^2).
    - `port_volume`: each actuator's supply port, m^3 (0.2 m of 10 mm hose and the
      actuator's gallery, 15 cm^3).
    """

    volume: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.5e-3))
    set_point: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(P_ATM + 80 * PSI))
    upstream: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(P_ATM + 120 * PSI))
    band: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(5 * PSI))
    reg_area: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(18e-6))
    reg_tau: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(2e-3))
    line_area: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.8 * np.pi * 25e-6))
    port_volume: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(15e-6))


def supply_pressures(s, supply: Supply, params: Params):
    """Plenum and port pressures (Pa abs) of the supply state ``s`` (6,), isothermal at
    ``t_atm``. **Returns** ``(P_plenum, P_ports (3,))``."""
    rt = params.gas_r * params.t_atm
    return s[0] * rt / supply.volume, s[2:5] * rt / supply.port_volume


def supply_rates(s, draws, supply: Supply, params: Params):
    """d(supply state)/dt for the actuators' supply draws ``draws`` (3,), kg/s (module
    doc). **Returns** the rates (6,)."""
    k, rg, ta = params.gas_k, params.gas_r, params.t_atm
    p_t, p_k = supply_pressures(s, supply, params)
    opening = jnp.clip((supply.set_point - p_t) / supply.band, -1.0, 1.0)
    da = (supply.reg_area * opening - s[1]) / supply.reg_tau
    md_fill, _ = mass_flow(jnp.maximum(s[1], 0.0), supply.upstream, ta, p_t, ta, k, rg)
    md_vent, _ = mass_flow(jnp.maximum(-s[1], 0.0), p_t, ta, params.p_atm, ta, k, rg)
    md_reg = md_fill - md_vent
    md_line, _ = mass_flow(supply.line_area, p_t, ta, p_k, ta, k, rg)
    dm_t = md_reg - jnp.sum(md_line)
    return jnp.concatenate([jnp.stack([dm_t, da]), md_line - draws, md_reg[None]])


def recovery_time(supply: Supply, params: Params):
    """The plenum's recovery time constant near its set point, s: ``tau_p = V band / (R T
    mdot_full)`` with ``mdot_full`` the regulator's flow at full open into the set point
    (the linearised plenum balance; the regulator's own lag ``reg_tau`` comes on top, the
    lines' fill is much faster). **Returns** ``tau_p``."""
    k, rg, ta = params.gas_k, params.gas_r, params.t_atm
    full, _ = mass_flow(supply.reg_area, supply.upstream, ta, supply.set_point, ta, k, rg)
    return supply.volume * supply.band / (rg * ta * full)


def supply_rest(supply: Supply, params: Params):
    """The supply at rest at its set point: plenum and ports at ``set_point``, regulator
    shut, nothing let in. **Returns** (6,)."""
    rt = params.gas_r * params.t_atm
    m_t = supply.set_point * supply.volume / rt
    m_k = supply.set_point * supply.port_volume / rt
    z = jnp.zeros(())
    return jnp.stack([m_t, z, m_k, m_k, m_k, z])


class HeadTiming(eqx.Module):
    """Each actuator's drive (stacked, leading axis 3: intake, intake, exhaust; their
    ``supply`` is unused, the port pressure replaces it) and its command phase, s after
    the head's time origin (commands of actuator k follow ``t - phase_k``)."""

    drives: Drive
    phase: jnp.ndarray  # (3,) s


def head_timing(intake: Drive, exhaust: Drive, lead_deg: float = EXHAUST_LEAD_DEG):
    """Both intakes on ``intake`` in phase at 0, the exhaust on ``exhaust`` ``lead_deg``
    crank deg earlier (720 deg per period). **Returns** a :class:`HeadTiming`."""
    drives = Drive(*(jnp.stack([jnp.asarray(getattr(intake, f)), jnp.asarray(getattr(intake, f)),
                                jnp.asarray(getattr(exhaust, f))])
                     for f in Drive.__dataclass_fields__))
    lead = jnp.mod(-lead_deg / 720.0 * intake.period, intake.period)
    return HeadTiming(drives=drives, phase=jnp.stack([0.0 * lead, 0.0 * lead, lead]))


def head_rest_state(params: Params, supply: Supply, timing: HeadTiming):
    """The head at rest: each actuator's :func:`rest_state` at the set point, the supply's
    :func:`supply_rest`. **Returns** (N_HEAD,)."""
    d = eqx.tree_at(lambda q: q.supply, timing.drives,
                    jnp.broadcast_to(supply.set_point, timing.drives.supply.shape))
    ys = jax.vmap(rest_state, in_axes=(None, 0))(params, d)
    return jnp.concatenate([ys.reshape(-1), supply_rest(supply, params)])


def head_derivatives(t, y, params: Params, supply: Supply, timing: HeadTiming):
    """The head's vector field: three level-one actuators (Eqs. 2.1-2.55) on their port
    pressures and the supply (:func:`supply_rates`). **Returns** (N_HEAD,)."""
    ya = y[: N_ACTUATORS * N_STATES].reshape(N_ACTUATORS, N_STATES)
    s = y[N_ACTUATORS * N_STATES:]
    _, p_k = supply_pressures(s, supply, params)
    drives = eqx.tree_at(lambda q: q.supply, timing.drives, p_k)
    field = jax.vmap(level_one_derivatives, in_axes=(0, 0, None, 0))
    da = field(t - timing.phase, ya, params, drives)
    ds = supply_rates(s, da[:, M_IN], supply, params)
    return jnp.concatenate([da.reshape(-1), ds])


_HEAD_SCALE = np.concatenate([np.tile(np.asarray(STATE_SCALE), N_ACTUATORS),
                              [1e-3, 1e-5, 1e-4, 1e-4, 1e-4, 1e-3]])


def _head_edges(timing: HeadTiming, t1):
    """Every actuator's solenoid edges in [0, t1] (sorted; the step controller's jumps)."""
    d = timing.drives
    per = jnp.stack([d.on_time * 0.0, d.lag, d.on_time, d.lag + d.on_time], axis=-1)  # (3, 4)
    n = 2
    k = jnp.arange(-1, n, dtype=jnp.float64)[:, None, None] * d.period[None, :, None]
    e = (k + per[None] + timing.phase[None, :, None]).reshape(-1)
    return jnp.sort(jnp.clip(e, 0.0, t1))


def _field_scaled(t, u, args):
    params, supply, timing = args
    return head_derivatives(t, u * _HEAD_SCALE, params, supply, timing) / _HEAD_SCALE


class HeadTrace(eqx.Module):
    """A head solve on the sample grid (SI): ``t`` (n,); ``states`` (n, N_HEAD); the
    plenum and port pressures ``p_plenum`` (n,), ``p_ports`` (n, 3); ``result`` (0 ok)."""

    t: jnp.ndarray
    states: jnp.ndarray
    p_plenum: jnp.ndarray
    p_ports: jnp.ndarray
    result: jnp.ndarray

    def lift(self, k: int = 0):
        """Actuator ``k``'s lift, m."""
        return self.states[:, k * N_STATES + LIFT_INDEX]


def simulate_head(params: Params, supply: Supply, timing: HeadTiming, y0, n_samples: int,
                  dt: float, *, rtol: float = 1e-6, atol: float = 1e-6,
                  max_steps: int = 8192):
    """One period of the head from ``y0`` (N_HEAD,): Tsit5 with PI steps on the scaled
    state, every actuator's solenoid edges as jump times (as :func:`epvajax.simulate`).

    **Arguments:** `params` (shared by the three actuators), `supply`, `timing`, `y0`,
    `n_samples` (static) samples of the grid ``j dt`` (s), tolerances and step budget.

    **Returns:** ``(HeadTrace, y_end)``. Jittable and vmappable.
    """
    t1 = timing.drives.period[0]
    grid = jnp.arange(n_samples, dtype=jnp.float64) * dt
    ctrl = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.4, icoeff=0.3),
        jump_ts=_head_edges(timing, t1))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_field_scaled), diffrax.Tsit5(), 0.0, t1, 1e-6,
        jnp.asarray(y0) / _HEAD_SCALE, args=(params, supply, timing),
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=jnp.minimum(grid, t1)),
                                    diffrax.SubSaveAt(t1=True)]),
        stepsize_controller=ctrl, max_steps=max_steps, throw=False)
    ys, yend = sol.ys
    ys = jnp.where((grid < t1)[:, None], ys * _HEAD_SCALE[None, :], jnp.nan)
    p_t, p_k = jax.vmap(lambda s: supply_pressures(s, supply, params))(ys[:, 60:])
    return HeadTrace(t=grid, states=ys, p_plenum=p_t, p_ports=p_k,
                     result=sol.result._value), yend[-1] * _HEAD_SCALE

"""The exhaust actuator with the level-one model of chapter 2 as plant, Eq. (4.1).

State: the ``N_STATES`` level-one states (:mod:`epvajax.level_one`) plus the
back-pressure gas mass ``m`` (kg) of :mod:`._cylinder`, one vector. The vector field is
``level_one_derivatives(t, y, params, drive, f_ext=-F_b, cmds=(c1, c2))`` with
``F_b = (P - P_atm) A_valve`` (Eq. 4.9) from the gas of mass ``m``, and
``dm/dt`` from Eqs. (4.3)-(4.6) with the valve lift ``y[Y]`` as the curtain opening.

Unlike the level-two plant, nothing here knows dt1 or dt2: the delays between the
solenoid commands and the air force come out of the solenoids, spools and port valves of
the level-one model. The controller's (level-two) model of this plant is identified from
its open-loop lift responses (:func:`epvajax.exhaust.identify_level_one`).

Integration: the controller decides the solenoid commands at the start of each 40 us
sample, so inside the controlled window every sample is one adaptive diffrax solve
(Tsit5, PID step control on the scaled state, the same tolerances as
:func:`epvajax.simulate`) with the commands held over it (exact: the commands are piecewise
constant on the sample grid); the step size carries from sample to sample. The rest of
the period, where the commands are known, is one solve with the edges as jump times.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..level_one import LIFT_INDEX as Y
from ..level_one import N_STATES, STATE_INDEX, STATE_SCALE, level_one_derivatives, rest_state
from ..level_one import VELOCITY_INDEX as YD
from ._cylinder import CycleGas, back_force, gas_rate

#: Scale of the back-pressure gas mass, kg (cylinder ~0.9 g at EVO, chamber ~3 g).
M_SCALE = 1e-3
P_P = STATE_INDEX["p_p"]
SCALE = np.concatenate([np.asarray(STATE_SCALE), [M_SCALE]])
RTOL = 1e-6  # as epvajax.simulate
ATOL = 1e-6
MAX_STEPS_SAMPLE = 256  # per 40 us sample (a few are taken; the cap only guards a failure)
MAX_STEPS_REST = 8192  # rest of the period


class L1State(eqx.Module):
    """Level-one exhaust plant state: scaled state vector and the solver's last step (s)."""

    u: jnp.ndarray  # (N_STATES + 1,) state / SCALE
    h: jnp.ndarray  # s, step size to start the next solve with
    fail: jnp.ndarray  # bool, a solve did not succeed


def initial_state(params, drive, m0):
    """The actuator at rest with a back-pressure gas of mass m0."""
    y = jnp.concatenate([rest_state(params, drive), jnp.reshape(m0, (1,))])
    return L1State(u=y / SCALE, h=jnp.asarray(2e-6), fail=jnp.asarray(False))


def with_gas(st: L1State, y_act, m0):
    """A state carrying the actuator's states ``y_act`` over with a new gas mass m0."""
    y = jnp.concatenate([y_act, jnp.reshape(m0, (1,))])
    return L1State(u=y / SCALE, h=jnp.asarray(2e-6), fail=st.fail)


def field(kind: str, t, y, params, drive, gas: CycleGas, s, cmds):
    """d/dt of the N_STATES + 1 states (SI) and the gas pressure (Pa abs)."""
    dm, p_gas = gas_rate(kind, y[N_STATES], y[Y], t, gas, params, s)
    dy = level_one_derivatives(t, y[:N_STATES], params, drive,
                               f_ext=-back_force(p_gas, params), cmds=cmds)  # fmt: skip
    return jnp.concatenate([dy, jnp.reshape(dm, (1,))]), p_gas


def pressure(kind: str, t, st: L1State, gas: CycleGas, params, s):
    """Gas pressure (Pa abs) at state st."""
    y = st.u * SCALE
    return gas_rate(kind, y[N_STATES], y[Y], t, gas, params, s)[1]


def lift(st: L1State):
    """(x, v): valve lift (m) and velocity (m/s)."""
    return st.u[Y] * SCALE[Y], st.u[YD] * SCALE[YD]


def air_force(st: L1State, params):
    """Air force on the actuator piston (P_p - P_atm) A_p, N (Eq. 2.23)."""
    return (st.u[P_P] * SCALE[P_P] - params.p_atm) * params.a_p


def _term(kind, params, drive, gas, s):
    def vf(t, u, cmds):
        return field(kind, t, u * SCALE, params, drive, gas, s, cmds)[0] / SCALE

    return diffrax.ODETerm(vf)


def _adjoint(forward: bool):
    """diffrax's forward-mode adjoint where the solve is differentiated by ``jax.jvp``
    (the smooth loop, :attr:`ExhaustConfig.smooth`), else its default."""
    return diffrax.ForwardMode() if forward else diffrax.RecursiveCheckpointAdjoint()


def step(kind: str, st: L1State, t, h, c1, c2, params, drive, gas, s, forward=False):
    """Advance from t to t + h with the solenoid commands (c1, c2) held (a command may be
    a fraction: the mean voltage over the sample); ``forward`` (static): forward mode."""
    ctrl = diffrax.PIDController(rtol=RTOL, atol=ATOL, pcoeff=0.4, icoeff=0.3)
    sol = diffrax.diffeqsolve(
        _term(kind, params, drive, gas, s), diffrax.Tsit5(), t, t + h,
        dt0=jnp.minimum(st.h, h), y0=st.u,
        args=(jnp.asarray(c1, jnp.float64), jnp.asarray(c2, jnp.float64)),
        saveat=diffrax.SaveAt(t1=True), stepsize_controller=ctrl,
        max_steps=MAX_STEPS_SAMPLE, throw=False, adjoint=_adjoint(forward),
    )  # fmt: skip
    # next start: the mean accepted step of this sample, a little longer (the controller
    # corrects it; diffrax does not return the step it proposed last)
    n_acc = jnp.maximum(sol.stats["num_accepted_steps"], 1)
    h_next = jnp.clip(1.5 * h / n_acc, 1e-9, h)
    ok = sol.result == diffrax.RESULTS.successful
    return L1State(u=sol.ys[-1], h=h_next, fail=st.fail | ~ok)


def rest(kind: str, st: L1State, t0, t1, ts, on_time, t2_off, params, drive, gas, s,
         forward=False):  # fmt: skip
    """One solve over the rest of the period [t0, t1] with solenoid 1 on before ``on_time``
    and solenoid 2 on before ``t2_off`` (edges as jump times); saves the states at ``ts``;
    ``forward`` (static): forward mode.

    Returns (final state, saved SI states (len(ts), N_STATES + 1)).
    """

    def vf(t, u, _):
        cmds = ((t < on_time).astype(jnp.float64), (t < t2_off).astype(jnp.float64))
        return field(kind, t, u * SCALE, params, drive, gas, s, cmds)[0] / SCALE

    jumps = jnp.stack([jnp.clip(on_time, t0, t1), jnp.clip(t2_off, t0, t1)])
    ctrl = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=RTOL, atol=ATOL, pcoeff=0.4, icoeff=0.3), jump_ts=jumps
    )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vf), diffrax.Tsit5(), t0, t1, dt0=st.h, y0=st.u,
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]),
        stepsize_controller=ctrl, max_steps=MAX_STEPS_REST, throw=False,
        adjoint=_adjoint(forward),
    )  # fmt: skip
    ys, yend = sol.ys
    out = L1State(u=yend[-1], h=st.h, fail=st.fail | (sol.result != diffrax.RESULTS.successful))
    return out, ys * SCALE[None, :]


def level_one_open_loop(kind: str, params, drive, gas: CycleGas, s, m0, lag, ts, t1,
                     max_steps=16384):  # fmt: skip
    """One open-loop cycle of the level-one exhaust plant, Eq. (4.1), in one solve.

    Solenoid 1 on over ``[0, drive.on_time)``, solenoid 2 over ``[lag, lag + on_time)`` (the
    edge at ``lag`` a jump time), from the actuator at rest with the back-pressure gas of
    mass ``m0`` (kg); Tsit5 with PID step control at :data:`RTOL`, :data:`ATOL`.

    **Arguments:** `kind` (``"blowdown"`` | ``"chamber"``), `params`, `drive`, `gas` the
    cycle's :class:`._cylinder.CycleGas`, `s` the exhaust settings, `m0` (kg), `lag` (s),
    `ts` the save times (s), `t1` the end of the solve (s), `max_steps`.

    **Returns:** the SI states at ``ts``, shape (len(ts), N_STATES + 1) (the level-one
    states, then the gas mass).
    """
    st = initial_state(params, drive, m0)
    on = drive.on_time

    def vf(t, u, _):
        cmds = ((t < on).astype(jnp.float64), ((t >= lag) & (t < lag + on)).astype(jnp.float64))
        return field(kind, t, u * SCALE, params, drive, gas, s, cmds)[0] / SCALE

    ctrl = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=RTOL, atol=ATOL, pcoeff=0.4, icoeff=0.3),
        jump_ts=jnp.stack([lag]),
    )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vf), diffrax.Tsit5(), 0.0, t1, dt0=2e-6, y0=st.u,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=ctrl, max_steps=max_steps,
        throw=False,
    )  # fmt: skip
    return sol.ys * SCALE[None, :]

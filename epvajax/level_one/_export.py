"""Exporting the level-one model to other integrators (SciPy, or anything else).

:func:`export_ode` returns the vector field in plain SI units together with the initial
state, the interval and the solenoid edge times at which an integrator must restart
(the only discontinuities of the model in time). The vector field and its Jacobian are
jitted JAX functions taking NumPy arrays, so a SciPy user writes::

    ode = epvajax.export_ode(params, op)
    sol = scipy.integrate.solve_ivp(ode.fun, (t_a, t_b), y, jac=ode.jac, method="LSODA", ...)

restarting at each of ``ode.jump_times`` (see :func:`solve_ivp_restarting`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._model import LIFT_INDEX, STATE_NAMES, STATE_SCALE, level_one_derivatives, rest_state
from .._operating import Drive, OperatingPoint
from .._params import Params
from ._simulate import _check_cycles, _edges


@jax.jit
def _vf(t, y, args):
    params, drive = args
    return level_one_derivatives(t, y, params, drive)


_jac = jax.jit(jax.jacfwd(_vf, argnums=1))


@dataclasses.dataclass(frozen=True)
class ExportedODE:
    """The level-one model as a plain ODE ``dy/dt = vector_field(t, y, args)`` (SI units).

    Attributes: ``vector_field(t, y, args)`` (jitted JAX function), ``jacobian(t, y,
    args)`` (its d/dy, jitted), ``y0`` (float64 vector), ``args`` (the parameter and drive
    pytrees), ``t0``, ``t1`` (s), ``jump_times`` (solenoid edges inside (t0, t1]: restart
    the integrator there), ``lift_index`` (the lift is ``y[lift_index]``, m),
    ``state_names``, ``atol`` (an absolute tolerance per state matching the scaling the
    built-in solver uses: ``base * atol`` gives a tolerance of ``base`` on the scaled state).
    ``fun(t, y)`` and ``jac(t, y)`` are the same bound to ``args`` and returning NumPy.
    """

    vector_field: object
    jacobian: object
    y0: np.ndarray
    args: tuple
    t0: float
    t1: float
    jump_times: np.ndarray
    lift_index: int
    state_names: tuple
    atol: np.ndarray

    def fun(self, t, y):
        return np.asarray(self.vector_field(t, y, self.args))

    def jac(self, t, y):
        return np.asarray(self.jacobian(t, y, self.args))


def export_ode(params: Params, op, cycles: int = 1) -> ExportedODE:
    """The level-one model at one operating point, for any integrator. See the module doc."""
    cycles = _check_cycles(cycles)
    drive = op.drive() if isinstance(op, OperatingPoint) else op
    if not isinstance(drive, Drive):
        raise TypeError("op must be an OperatingPoint or a Drive")
    t1 = cycles * float(drive.period)
    edges = np.asarray(_edges(drive, cycles))
    edges = np.unique(edges[(edges > 0.0) & (edges < t1)])
    return ExportedODE(
        vector_field=_vf,
        jacobian=_jac,
        y0=np.asarray(rest_state(params, drive), dtype=np.float64),
        args=(params, drive),
        t0=0.0,
        t1=t1,
        jump_times=edges,
        lift_index=LIFT_INDEX,
        state_names=STATE_NAMES,
        atol=np.asarray(STATE_SCALE, dtype=np.float64),
    )


def solve_ivp_restarting(ode: ExportedODE, t_eval, method="LSODA", rtol=1e-6, atol=1e-6, **kw):
    """Integrate an exported ODE with ``scipy.integrate.solve_ivp``, restarting at every
    jump time (the solenoid edges), as a careful SciPy user would.

    ``atol`` applies to the scaled state (it is multiplied by ``ode.atol`` per component),
    so tolerances mean the same as for :func:`epvajax.simulate`.

    **Returns:** ``(y, nfev)``: ``y`` of shape (states, len(t_eval)) and the number of
    right-hand-side evaluations.
    """
    from scipy.integrate import solve_ivp

    t_eval = np.asarray(t_eval, dtype=np.float64)
    bounds = np.concatenate([[ode.t0], ode.jump_times, [ode.t1]])
    y = np.asarray(ode.y0, dtype=np.float64)
    out = np.full((y.size, t_eval.size), np.nan)
    nfev = 0
    atol_vec = atol * ode.atol
    jac = ode.jac if method in ("LSODA", "BDF", "Radau") else None
    for a, b in zip(bounds[:-1], bounds[1:]):
        last = b == ode.t1
        sel = (t_eval >= a) & ((t_eval <= b) if last else (t_eval < b))
        ts = t_eval[sel]
        if ts.size == 0 or ts[-1] < b:
            ts = np.append(ts, b)  # also integrate to the segment's end (the next start)
        sol = solve_ivp(
            ode.fun, (a, b), y, method=method, t_eval=ts, rtol=rtol, atol=atol_vec, jac=jac, **kw
        )
        if sol.status < 0:
            raise RuntimeError(f"solve_ivp ({method}) failed on [{a}, {b}]: {sol.message}")
        out[:, sel] = sol.y[:, : int(np.count_nonzero(sel))]
        nfev += sol.nfev
        y = sol.y[:, -1]
    return out, nfev

"""Model reduction: the level-two parameters that best reproduce a level-one lift trace.

The two models share mass, spring, areas, oil and damper geometry (taken from one
:class:`epvajax.Params`); the level-two model's own parameters are fitted to the
level-one (or a measured) lift by least squares on the closed-form trace:
``c_f1``, ``c_f2``, ``air_fraction`` (the effective share of the supply pressure over the
pulse) and the delays ``dt1``, ``dt2``, ``dt_off`` (any of them can be held, ``fixed``).
Levenberg-Marquardt (optimistix) on
forward-mode sensitivities, in an unconstrained space (logs for the positive parameters).

One trace fixes the model at one operating point; several traces at different lags (``lift``
of shape ``(K, n)`` with their ``lags``) fit one set of parameters to all of them, so that
the model's lift against the lag, which the lift feedforward inverts, follows the level-one
model over the reference range and not only at the point of one trace.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .._errors import EpvaError
from ._model import DEFAULT_DT_OFF, cycle_trace, level_two_cycle, level_two_params

FIT_NAMES = ("c_f1", "c_f2", "air_fraction", "dt1", "dt2", "dt_off")
_MS = 1e-3


class Reduction(eqx.Module):
    """Result of :func:`reduce_level_one`: fitted values (SI) and the fit's RMS error."""

    c_f1: jnp.ndarray
    c_f2: jnp.ndarray
    air_fraction: jnp.ndarray
    dt1: jnp.ndarray
    dt2: jnp.ndarray
    dt_off: jnp.ndarray
    rms: jnp.ndarray  # m
    peak_error: jnp.ndarray  # level-two peak minus the trace's peak, m
    steps: jnp.ndarray

    def params(self, params, drive):
        """The :class:`LevelTwoParams` of this reduction for ``params`` and ``drive``."""
        return level_two_params(
            params, drive, dt_off=self.dt_off, air_fraction=self.air_fraction,
            c_f1=self.c_f1, c_f2=self.c_f2, dt1=self.dt1, dt2=self.dt2,
        )


_LOG = ("c_f1", "c_f2", "air_fraction")  # fitted in logs (positive); the delays in ms


def _to_x(name, value):
    v = jnp.asarray(value, dtype=jnp.float64)
    return jnp.log(v) if name in _LOG else v / _MS


def _from_x(name, x):
    return jnp.exp(x) if name in _LOG else x * _MS


@eqx.filter_jit
def reduce_level_one(params, drive, t, lift, *, lags=None, init=None, fixed=None,
                     max_steps: int = 200):
    """Fit the level-two parameters to one cycle's lift trace, or to several (model reduction).

    **Arguments:** level-one `params`, the `drive` the trace was made with, sample times
    `t` (s, from the solenoid-1 command) and `lift` (m, NaN samples ignored): one trace
    ``(n,)``, or ``(K, n)`` traces made with the solenoid lags `lags` ``(K,)`` (s; the rest of
    the drive as `drive`); `init` a dict of starting values (SI) for any of ``FIT_NAMES``;
    `fixed` a dict of values (SI) for any of ``FIT_NAMES`` that are held, not fitted (e.g.
    the delays measured from the traces; its keys are static under jit).

    **Returns:** a :class:`Reduction` (``rms`` over all traces, ``peak_error`` the largest
    in magnitude).
    """
    lift = jnp.asarray(lift)
    multi = lift.ndim == 2
    lags = jnp.atleast_1d(jnp.asarray(drive.lag if lags is None else lags, dtype=jnp.float64))
    lift2 = lift if multi else lift[None, :]
    start = dict(
        c_f1=params.c_f1, c_f2=params.c_f2, air_fraction=0.6, dt1=params.dt1,
        dt2=params.dt2, dt_off=DEFAULT_DT_OFF,
    )
    if init:
        start.update(init)
    fixed = dict(fixed or {})
    for k in list(start) + list(fixed):
        if k not in FIT_NAMES:
            raise EpvaError(f"reduce_level_one: unknown parameter {k!r} (one of {FIT_NAMES})")
    free = tuple(k for k in FIT_NAMES if k not in fixed)
    if not free:
        raise EpvaError("reduce_level_one: every parameter is fixed, nothing to fit")
    x0 = jnp.stack([_to_x(k, start[k]) for k in free])

    def _unpack(x):
        v = {k: jnp.asarray(fixed[k], dtype=jnp.float64) for k in fixed}
        v.update({k: _from_x(k, x[i]) for i, k in enumerate(free)})
        return v

    valid = jnp.isfinite(lift2)
    y_obs = jnp.where(valid, lift2, 0.0)

    def model(x):
        v = _unpack(x)
        p2 = level_two_params(
            params, drive, dt_off=v["dt_off"], air_fraction=v["air_fraction"],
            c_f1=v["c_f1"], c_f2=v["c_f2"], dt1=v["dt1"], dt2=v["dt2"],
        )

        def one(lag):
            cyc = level_two_cycle(p2, lag, drive.on_time)
            return cycle_trace(p2, cyc, t)[0], cyc.y_max

        return jax.vmap(one)(lags)

    def residuals(x, _):
        y, _ = model(x)
        return jnp.where(valid, (y - y_obs) / 1e-3, 0.0).ravel()

    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10)
    sol = optx.least_squares(
        residuals, solver, x0, max_steps=max_steps, throw=False,
        options=dict(jac="fwd"),
    )
    x = sol.value
    y, y_max = model(x)
    n = jnp.maximum(jnp.sum(valid), 1)
    rms = jnp.sqrt(jnp.sum(jnp.where(valid, (y - y_obs) ** 2, 0.0)) / n)
    v = _unpack(x)
    pe = y_max - jnp.max(jnp.where(valid, lift2, -jnp.inf), axis=1)
    peak_error = pe[jnp.argmax(jnp.abs(pe))]
    return Reduction(
        rms=rms,
        peak_error=peak_error,
        steps=sol.stats["num_steps"],
        **v,
    )

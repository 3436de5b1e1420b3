"""Profile-likelihood intervals of a fit's physical parameters.

For a parameter ``theta`` the profile loss is ``L_p(theta) = min 0.5 sum r^2`` over every
other fitted quantity (physical and nuisance) with ``theta`` held; its 95 % interval is the
set where ``2 (L_p(theta) - L_min) / s^2`` stays below the chi-square(1) 95 % point
(:data:`CHI2_95` = 3.84; Venzon and Moolgavkar 1988, Appl. Statist. 37(1) 87-94), with
``s^2`` the fit's residual variance. Unlike the Gauss-Newton interval (value +- 1.96 se)
it follows the loss where the model is nonlinear in the parameter, and it is the same in
any parametrisation, so it is searched in the optimiser's unconstrained coordinate of the
parameter (:mod:`epvajax.fitting._bijectors`): the ends map back through the bijector and
an interval that reaches a bound ends there (marked).

The search on each side: the first trial at the Gauss-Newton end (1.96 standard errors in
the unconstrained coordinate), then steps out (at most doubling) until the threshold is
crossed, then interpolation of the signed root ``sqrt(q)`` (linear in the coordinate for
a quadratic loss) inside the bracket until ``q`` is within :data:`Q_TOL` of the threshold.
Each trial re-fits the other quantities by the fit's Levenberg-Marquardt driver
(:func:`epvajax.fitting.lm_drive`), started from the nearest trial's optimum moved along
the Gauss-Newton regression of the others on the parameter.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types

import jax
import jax.numpy as jnp
import numpy as np

from epvajax import EpvaError

from ._bijectors import Interval, Log
from ._driver import lm_drive
from ._model import _RES_JIT, evaluate_full
from ._stopping import normal_equations

#: chi-square(1) 95 % point: 2 (L_p - L_min) / s^2 at the ends of a 95 % profile interval
CHI2_95 = 3.841458820694124
#: A side's search stops when ``q`` is within this of the threshold (0.01 of 3.84 moves
#: the end by about 0.0013 standard errors).
Q_TOL = 0.01
#: Trial re-fits per side at most.
MAX_TRIALS = 14
#: Furthest a side is searched, in standard errors of the unconstrained coordinate; a
#: profile still below the threshold there is open on that side (reported as a bound).
MAX_SE = 60.0


@dataclasses.dataclass(frozen=True)
class ProfileInterval:
    """A profile-likelihood interval (SI units of the parameter).

    ``interval``: its ends; ``at_bound``: per end whether the profile stayed below the
    threshold up to the parameter's bound (its bijector's end, or :data:`MAX_SE` standard
    errors out), so that end is the bound, not a crossing; ``q``: ``2 (L_p - L_min) / s^2``
    at each end as found; ``refits``: the re-fits it took."""

    interval: tuple[float, float]
    at_bound: tuple[bool, bool]
    q: tuple[float, float]
    refits: int

    def as_dict(self):
        return {"interval": list(self.interval), "at_bound": list(self.at_bound),
                "q": list(self.q), "refits": self.refits}


@functools.partial(jax.jit, static_argnums=1)
def _put(v, i, value):
    """``v`` (P - 1,) with ``value`` inserted at index ``i``."""
    return jnp.concatenate([v[:i], jnp.reshape(jnp.asarray(value, v.dtype), (1,)), v[i:]])


@functools.partial(jax.jit, static_argnums=1)
def _drop(u, i):
    """``u`` without entry ``i`` (the last axis: a vector's entry, a matrix's column)."""
    return jnp.concatenate([u[..., :i], u[..., i + 1:]], axis=-1)


def refit_fixed(full_fn, res_fn, u_start, i, settings, n_obs):
    """Re-fit every entry of ``u`` but ``i`` (held at ``u_start[i]``) by :func:`lm_drive`.

    **Returns:** ``(loss 0.5 sum r^2 from res_fn, the full point (P,), converged)``."""
    ui = u_start[i]

    def full_red(v):
        out = full_fn(_put(v, i, ui))
        return out[0], _drop(out[1], i)

    drive = lm_drive(full_red, lambda v: res_fn(_put(v, i, ui)), _drop(u_start, i),
                     settings, n_obs, lambda *a: None)
    u = _put(drive.u, i, ui)
    loss = 0.5 * float(jnp.sum(res_fn(u) ** 2))
    return (loss if math.isfinite(loss) else math.inf), u, drive.converged


def _next_t(lo, hi, threshold):
    """The next trial distance from the best below (``lo``) and above (``hi``) the threshold
    (``(t, q)`` pairs; ``hi`` None before a crossing)."""
    (t0, q0) = lo
    if hi is None:  # step out: where a quadratic through q0 reaches it, at most doubling
        grow = math.sqrt(threshold / q0) if q0 > 0 else 2.0
        return t0 * min(max(grow, 1.1), 2.0)
    t1, q1 = hi
    if not math.isfinite(q1):
        return 0.5 * (t0 + t1)
    s0, s1, s = math.sqrt(max(q0, 0.0)), math.sqrt(q1), math.sqrt(threshold)
    t = t0 + (s - s0) * (t1 - t0) / max(s1 - s0, 1e-300)
    # stay inside the bracket, away from its ends (a bisection step where it would not)
    return min(max(t, t0 + 0.05 * (t1 - t0)), t1 - 0.05 * (t1 - t0))


def profile_side(refit, u_hat, i, se_i, sign, loss_min, s2, slope, *,
                 threshold=CHI2_95, t_max=None):
    """One end of the profile interval of entry ``i`` of ``u`` (module docstring).

    **Arguments:** `refit(u_start) -> (loss, u)` re-fits all but entry ``i`` (held at
    ``u_start[i]``); `u_hat` the optimum (P,) with loss `loss_min`; `se_i` the standard
    error of ``u[i]``; `sign` +1 or -1 (the side); `s2` the residual variance (loss units
    x 2); `slope` (P,) the Gauss-Newton regression of ``u`` on ``u[i]`` (``Cov[:, i] /
    Cov[i, i]``: how the others move with it), for the start points; `t_max` the furthest
    distance searched (default :data:`MAX_SE` ``se_i``).

    **Returns:** ``(t, q, reached, refits)``: the end at ``u_hat[i] + sign t``, its ``q``,
    whether ``q`` reached the threshold there (False: ``t = t_max``, open side).
    """
    t_max = MAX_SE * se_i if t_max is None else t_max
    lo, hi = (0.0, 0.0), None
    best = {0.0: np.asarray(u_hat)}
    t = math.sqrt(threshold) * se_i
    for k in range(1, MAX_TRIALS + 1):
        t = min(t, t_max)
        near = min(best, key=lambda x: abs(x - t))
        start = jnp.asarray(best[near] + sign * (t - near) * slope)
        loss, u = refit(start)
        q = 2.0 * (loss - loss_min) / s2
        if q < threshold:
            lo = (t, q)
            best[t] = np.asarray(u)
            if t >= t_max:
                return t, q, False, k
        else:
            hi = (t, q)
            if math.isfinite(q):
                best[t] = np.asarray(u)
        if hi is not None and abs(hi[1] - threshold) <= Q_TOL:
            return hi[0], hi[1], True, k
        if abs(lo[1] - threshold) <= Q_TOL:
            return lo[0], lo[1], True, k
        t = _next_t(lo, hi, threshold)
    end = hi if hi is not None else lo
    return end[0], end[1], hi is not None, MAX_TRIALS


def _bound_of(b, upper: bool):
    """The end of bijector ``b``'s range on one side (None where open or unbounded)."""
    if isinstance(b, Interval):
        return b.hi if upper else b.lo
    if isinstance(b, Log) and not upper:
        return b.low
    return None


def _settings_of(result, max_iter):
    s = dict(result.settings)
    s["max_iter"] = max_iter
    return types.SimpleNamespace(**s)


def profile_intervals(result, names=None, *, threshold: float = CHI2_95,
                      max_iter: int = 30) -> dict[str, ProfileInterval]:
    """Profile-likelihood intervals of a fit's physical parameters (module docstring).

    **Arguments:**

    - `result`: a :class:`FitResult` of :func:`epvajax.fitting.fit` (least squares: its
      ``loss`` setting ``l2``).
    - `names`: the parameters (default every fitted physical parameter with a standard
      error; one at its bound has none and is left out).
    - `threshold`: the level of ``2 (L_p - L_min) / s^2`` at the ends (default
      :data:`CHI2_95`, 95 %).
    - `max_iter`: Levenberg-Marquardt iterations of each re-fit at most.

    **Returns:** ``{name: ProfileInterval}`` (SI).

    **Raises:** :class:`epvajax.EpvaError` for an unknown name or a Huber-loss fit.
    """
    if result.settings.get("loss", "l2") != "l2":
        raise EpvaError("profile intervals need the least-squares loss (loss='l2')")
    model, u_hat = result._model, jnp.asarray(result._u)
    full_fn = result._evaluate or evaluate_full
    if names is None:  # a parameter at its bound has no standard error: not profiled
        names = [n for n, e in result.parameters.items() if math.isfinite(e.stderr)]
    return profile_problem(
        lambda v: full_fn(model, v)[:2], lambda v: _RES_JIT(model, v), u_hat,
        {n: (k, getattr(model.props, n).bijector) for k, n in enumerate(result.parameters)},
        result.residual_stats["sigma_mm"] ** 2, _settings_of(result, max_iter),
        result.residual_stats["n_samples"], names=names, threshold=threshold)


def profile_problem(full_fn, res_fn, u_hat, entries, s2, settings, n_obs, *, names=None,
                    threshold=CHI2_95) -> dict[str, ProfileInterval]:
    """Profile intervals of a least-squares problem in optimiser units.

    **Arguments:** `full_fn(u) -> (r, J)` and `res_fn(u) -> r` (residuals of ``u`` (P,));
    `u_hat` the optimum; `entries` ``{name: (index into u, bijector)}``; `s2` the residual
    variance; `settings` the driver's tolerances (as :func:`lm_drive`); `n_obs` the
    observed samples; `names`, `threshold` as :func:`profile_intervals`.

    **Returns:** ``{name: ProfileInterval}`` in the bijectors' (physical) units.
    """
    names = list(entries) if names is None else list(names)
    for n in names:
        if n not in entries:
            raise EpvaError(f"profile: {n!r} is not a fitted parameter "
                            f"(fitted: {', '.join(entries)})")
    r_hat, jac_hat = full_fn(u_hat)[:2]
    a, _, _ = normal_equations(jac_hat, r_hat)
    loss_min = 0.5 * float(jnp.sum(res_fn(u_hat) ** 2))
    cov = s2 * np.linalg.pinv(a)
    out = {}
    for n in names:
        i, b = entries[n]
        if not (cov[i, i] > 0 and math.isfinite(cov[i, i])):
            continue
        se_i = math.sqrt(cov[i, i])
        slope = cov[:, i] / cov[i, i]

        def refit(start, i=i):
            loss, u, _ = refit_fixed(full_fn, res_fn, start, i, settings, n_obs)
            return loss, u

        ends, flags, qs, refits = [], [], [], 0
        for sign in (-1.0, 1.0):
            t, q, reached, k = profile_side(refit, u_hat, i, se_i, sign, loss_min, s2, slope,
                                            threshold=threshold)
            u_end = float(u_hat[i]) + sign * t
            upper = bool(b.forward(u_hat[i] + 1.0) > b.forward(u_hat[i]))  # increasing?
            side_up = (sign > 0) == upper
            at_bound = not reached
            value = float(b.forward(u_end))
            if at_bound and _bound_of(b, side_up) is not None:
                value = float(_bound_of(b, side_up))
            ends.append(value)
            flags.append(at_bound)
            qs.append(q)
            refits += k
        order = np.argsort(ends)
        out[n] = ProfileInterval(interval=tuple(float(ends[j]) for j in order),
                                 at_bound=tuple(bool(flags[j]) for j in order),
                                 q=tuple(float(qs[j]) for j in order), refits=refits)
    return out

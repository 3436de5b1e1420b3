"""The Levenberg-Marquardt driver's stopping rules, as small pure functions of the iterate.

After an accepted step the fit has converged when any of four rules holds
(:func:`accepted_step_verdict`): the step is small in standard errors, the local
Gauss-Newton optimum is near, the step is small relative to ``|u|``, or the loss fell by a
negligible fraction. After a rejected step, a loss that missed the local model's
prediction by more than the model promises to its optimum, that optimum near, ends the
fit at the loss's resolution (:func:`below_resolution`). When no step makes progress
(:func:`no_progress`) the point is judged by :func:`stall_verdict`. Distances are in
standard errors of the estimate, from the Gauss-Newton covariance ``s^2 (J^T J)^-1`` with
``s^2 = SSR / (N - P)``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

#: LM gives up on improving after this many rejected steps in a row. The loss is only
#: piecewise smooth in the per-cycle shift (linear interpolation on the sample grid) and
#: noisy at the ODE tolerance, so a few rejections happen near the optimum; on 3 cycles of
#: the shipped 24 ms data, 3 rejections left the fit 0.3 s^2 above the optimum
#: ("stalled"), 10 reached a step below 0.01 standard errors.
MAX_REJECTIONS = 10


def normal_equations(jac, r) -> tuple[np.ndarray, np.ndarray, float]:
    """``(J^T J (P, P), J^T r (P,), r^T r)`` as host arrays, by NumPy (in XLA the products
    sum in another order: the stopping rules and the Gauss-Newton trial step would move in
    their last bits, and a fit's path near its optimum with them)."""
    jac, r = np.asarray(jac), np.asarray(r)
    return jac.T @ jac, jac.T @ r, float(r @ r)


def gauss_newton_distance(jac, r, n_obs: int) -> tuple[float, np.ndarray]:
    """Distance from the current point to the optimum of the local Gauss-Newton model, in
    standard errors (Mahalanobis), and the standard errors themselves (optimiser units).

    With g = J^T r and A = J^T J the Gauss-Newton step is d = -A^-1 g and the covariance of
    the estimate s^2 A^-1 (s^2 = SSR / (N - P)), so ``sqrt(d^T A d / s^2) =
    sqrt(g^T A^-1 g / s^2)`` is how many standard errors (in the metric of the confidence
    ellipsoid) the point lies from where the linearised problem has its minimum; the
    loss there is lower by ``s^2 / 2`` times its square.

    **Arguments:** `jac` (N, P) and `r` (N,) at the point; `n_obs` the number of observed
    samples N (masked rows excluded).

    **Returns:** ``(distance, standard errors (P,))``.
    """
    a, g, rr = normal_equations(jac, r)
    a_pinv = np.linalg.pinv(a)
    s2 = rr / max(n_obs - a.shape[0], 1)
    d2 = float(g @ a_pinv @ g) / max(s2, 1e-300)
    se = np.sqrt(np.maximum(s2 * np.diag(a_pinv), 1e-300))
    return math.sqrt(max(d2, 0.0)), se


def gauss_newton_step(jac, r):
    """The undamped Gauss-Newton step ``-(J^T J)^+ J^T r`` (optimiser units), a jnp array."""
    a, g, _ = normal_equations(jac, r)
    return jnp.asarray(-np.linalg.pinv(a) @ g)


def is_small_step(step, u, xtol: float) -> bool:
    """Whether ``max |step| <= xtol (max |u| + xtol)`` (``u`` the point after the step)."""
    u_max = float(jnp.max(jnp.abs(u)))
    return float(jnp.max(jnp.abs(step))) <= xtol * (u_max + xtol)


def is_small_loss_change(loss_old: float, loss_trial: float, ftol: float) -> bool:
    """Whether the loss fell by at most the fraction ``ftol`` of ``loss_old`` in a step."""
    return (loss_old - loss_trial) <= ftol * max(loss_old, 1e-300)


def accepted_step_verdict(step_se: float, gn_distance: float, small_step: bool,
                          small_loss_change: bool, se_tol: float, gn_tol: float) -> str | None:
    """The stop reason after an accepted step, or None to go on.

    **Arguments:** `step_se` the largest step component in its standard errors;
    `gn_distance` the Mahalanobis distance to the Gauss-Newton optimum
    (:func:`gauss_newton_distance`); `small_step`, `small_loss_change` from
    :func:`is_small_step` and :func:`is_small_loss_change`; the tolerances `se_tol` and
    `gn_tol` (standard errors). The rules are checked in that order; the first that holds
    names the reason.
    """
    if step_se <= se_tol:
        return f"step below {se_tol:g} standard errors"
    if gn_distance <= gn_tol:
        return f"Gauss-Newton optimum within {gn_tol:g} standard errors"
    if small_step:
        return "small step"
    if small_loss_change:
        return "small loss change"
    return None


def no_progress(predicted: float, loss: float, rejections: int) -> bool:
    """Whether LM has stopped making progress after a rejected step: the predicted gain is
    below ``1e-7`` of the loss (the ODE solve's own noise), or ``MAX_REJECTIONS`` steps in
    a row were rejected."""
    return float(predicted) <= 1e-7 * max(loss, 1e-300) or rejections >= MAX_REJECTIONS


def promised_gain(jac, r, n_obs: int) -> tuple[float, float]:
    """The Gauss-Newton distance d (standard errors, :func:`gauss_newton_distance`) and the
    loss reduction the local model promises all the way to its optimum, ``s^2 d^2 / 2``
    (mm^2; ``s^2 = SSR / (N - P)``)."""
    d, _ = gauss_newton_distance(jac, r, n_obs)
    rr = float(np.sum(np.asarray(r) ** 2))
    s2 = rr / max(n_obs - np.asarray(jac).shape[1], 1)
    return d, 0.5 * s2 * d * d


def below_resolution(gn_distance: float, promised: float, loss_old: float,
                     loss_trial: float, predicted: float, resolution_gn_tol: float) -> bool:
    """Whether a rejected step shows that the loss cannot resolve the rest of the way.

    The local model's optimum is within `resolution_gn_tol` standard errors and the whole
    gain it promises there, `promised` (``s^2 d^2 / 2``, :func:`promised_gain`), is at most
    how far the loss at the trial missed the model's prediction,
    ``|loss_trial - (loss_old - predicted)|``: a loss whose noise in ``u`` (the ODE solve's
    step sequence, the per-cycle shift's interpolation) is that large cannot confirm a
    smaller gain, so further damped steps wander inside the noise. Non-finite losses never
    count."""
    miss = abs(loss_trial - (loss_old - float(predicted)))
    return (np.isfinite(miss) and gn_distance <= resolution_gn_tol
            and promised <= miss)


def stall_conditions(gn_distance: float, loss: float, loss_start: float, last_se: float,
                     stall_gn_tol: float, settle_tol: float) -> tuple[bool, bool, bool]:
    """The three ways a point where no step is accepted can be an optimum:
    ``(near, tiny, settled)``.

    - near: the Gauss-Newton optimum is within `stall_gn_tol` standard errors.
    - tiny: the loss is a millionfold below its start `loss_start` (noise-free data: the
      residuals are the ODE solve's own error, not smooth in u, so no point is within a
      Gauss-Newton tolerance of an optimum).
    - settled: the last accepted step, `last_se` standard errors, was below `settle_tol`
      (the Gauss-Newton model can be wrong where LM rejects its steps: the sensitivities
      are not error-controlled, docs/FITTING.md).
    """
    near = gn_distance <= stall_gn_tol
    tiny = loss <= 1e-6 * loss_start
    settled = last_se <= settle_tol
    return near, tiny, settled


def stall_verdict(gn_distance: float, last_se: float, near: bool, tiny: bool, settled: bool,
                  refuted: bool, gn_rise: float) -> tuple[bool, str]:
    """``(converged, reason)`` where no further step is accepted.

    **Arguments:** `gn_distance` and `last_se` (standard errors) and the conditions of
    :func:`stall_conditions`; `refuted`: the loss at the Gauss-Newton optimum (the undamped
    step) did not fall, by `gn_rise` (mm^2), so neither a damped step down to steepest
    descent nor the model's optimum lowers the loss, which is flat to its resolution.
    Converged if any of the four holds; otherwise the fit stalled.
    """
    converged = near or tiny or settled or refuted
    if near:
        reason = (f"no further step accepted; Gauss-Newton optimum {gn_distance:.2g} "
                  "standard errors away")
    elif tiny:
        reason = "at the ODE solver's resolution (loss a millionfold below its start)"
    elif settled:
        reason = (f"settled: last step {last_se:.2g} standard errors, no further "
                  f"step accepted (Gauss-Newton estimate {gn_distance:.2g} standard errors)")
    elif refuted:
        reason = (f"at the loss's resolution: no damped step and not the "
                  f"Gauss-Newton optimum ({gn_distance:.2g} standard errors away by its "
                  f"model, loss {gn_rise:+.3g} there) lowers the loss")
    else:
        reason = f"stalled {gn_distance:.2g} standard errors from the Gauss-Newton optimum"
    return converged, reason

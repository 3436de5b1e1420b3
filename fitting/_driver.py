"""The optimisers behind :func:`epvajax.fitting.fit`: the Levenberg-Marquardt driver on
:mod:`epvajax.lsq` (default), optimistix's Levenberg-Marquardt, and optax's Adam / SGD.

Each driver takes the problem as functions of the unconstrained vector ``u`` only, so any
model can stand behind them, and returns a :class:`DriveResult`. ``record(iteration, loss,
u, extra)`` is called at the start point and after every accepted iterate (the fit's
history and progress display).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from epvajax.lsq import LMState, lm_init, lm_propose, lm_update

from ._stopping import (
    accepted_step_verdict,
    below_resolution,
    gauss_newton_distance,
    gauss_newton_step,
    is_small_loss_change,
    is_small_step,
    no_progress,
    promised_gain,
    stall_conditions,
    stall_verdict,
)


class DriveResult(NamedTuple):
    """What a driver returns: the final point ``u``, the iterations taken, whether it
    converged and why it stopped, and the time of its first evaluation (compilation
    included; 0 where not measured)."""

    u: Any
    iterations: int
    converged: bool
    reason: str
    first_evaluation_s: float


def _loss(r) -> float:
    """``0.5 sum r^2`` as a float."""
    return float(0.5 * jnp.sum(r**2))


@dataclasses.dataclass
class _LMRun:
    """The LM driver's mutable state between iterations.

    ``eval_mode``: ``state.r`` comes from the residual program (from the first rejected
    step on). Until then a trial point gets residuals and Jacobian in one call of the one
    program with the solve; from then on (LM near its optimum: the next trials are likely
    rejected too) the residuals alone, from the residual program, the current point's
    re-taken from it once, and the Jacobian from the one program only where a step is
    accepted. All residuals compared are thus from one program: the two round differently
    at the solve's tolerance, which on noise-free data is more than the loss changes near
    the optimum (an accepted step whose loss by the other program rose 4x).
    """

    full_fn: Any
    res_fn: Any
    settings: Any
    n_obs: int
    record: Any
    state: LMState
    loss_start: float
    eval_mode: bool = False
    rejections: int = 0
    last_se: float = float("inf")  # the last recorded step, in standard errors

    def trial(self, step):
        """Residuals and Jacobian at ``u + step`` (the Jacobian the current one in
        ``eval_mode``, replaced where the step is accepted)."""
        if self.eval_mode:
            return self.res_fn(self.state.u + step), self.state.jac
        out = self.full_fn(self.state.u + step)
        return out[0], out[1]

    def log(self, it, loss, extra):
        """Record an iterate and remember its step in standard errors."""
        self.last_se = extra["step_se"]
        self.record(it, loss, self.state.u, extra)


def _accepted(run: _LMRun, it, step, rho, r_new, loss_old) -> str | None:
    """Book an accepted step (its Jacobian from the one program in ``eval_mode``) and
    return the stop reason if a convergence rule holds (:func:`accepted_step_verdict`)."""
    s = run.settings
    run.rejections = 0
    if run.eval_mode:  # r_new from the residual program: the Jacobian alone
        run.state = run.state._replace(jac=run.full_fn(run.state.u)[1])
    state = run.state
    loss_new = _loss(state.r)
    d_gn, se_u = gauss_newton_distance(state.jac, state.r, run.n_obs)
    step_se = float(np.max(np.abs(np.asarray(step)) / se_u))
    run.log(it, loss_new, dict(lam=float(state.lam), rho=float(rho), step_se=step_se,
                               gn_distance_se=d_gn))
    small_step = is_small_step(step, state.u, s.xtol)
    # the trial's loss, from the same program as loss_old
    small_f = is_small_loss_change(loss_old, _loss(r_new), s.ftol)
    return accepted_step_verdict(step_se, d_gn, small_step, small_f, s.se_tol, s.gn_tol)


def _try_gauss_newton(run: _LMRun, it, loss_old) -> tuple[bool, float]:
    """Test the local Gauss-Newton model by the loss at its optimum (the undamped step,
    residuals from the program of the rejected trials). A lower loss there is progress:
    the step is taken and recorded. Returns ``(taken, loss at the Gauss-Newton optimum)``."""
    state = run.state
    step_gn = gauss_newton_step(state.jac, state.r)
    r_gn = run.res_fn(state.u + step_gn)
    loss_gn = _loss(r_gn)
    if np.isfinite(loss_gn) and loss_gn < loss_old:
        run.state = state._replace(u=state.u + step_gn, r=r_gn,
                                   jac=run.full_fn(state.u + step_gn)[1])
        d_new, se_u = gauss_newton_distance(run.state.jac, run.state.r, run.n_obs)
        step_se = float(np.max(np.abs(np.asarray(step_gn)) / se_u))
        run.log(it, loss_gn, dict(lam=float(run.state.lam), rho=float("nan"), step_se=step_se,
                                  gn_distance_se=d_new, gauss_newton_step=True))
        run.rejections = 0
        return True, loss_gn
    return False, loss_gn


def _rejected(run: _LMRun, it, pred, loss_old, loss_trial):
    """Book a rejected step. Returns None to go on, or ``(converged, reason)`` to stop.

    Where the loss at the trial ``loss_trial`` missed the model's prediction by more than
    the model promises all the way to its optimum, within ``resolution_gn_tol`` standard
    errors (:func:`below_resolution`), the point is converged at the loss's resolution.
    Where no step makes progress (:func:`no_progress`) the point is an optimum if the local
    Gauss-Newton model agrees, the loss is at the solve's resolution, or the fit has
    settled (:func:`stall_conditions`); failing those, the Gauss-Newton optimum itself is
    tried (:func:`_try_gauss_newton`) and a loss that does not fall there refutes the
    model's distance (:func:`stall_verdict`)."""
    s = run.settings
    run.rejections += 1
    if not run.eval_mode:
        run.state = run.state._replace(r=run.res_fn(run.state.u))
        loss_old = _loss(run.state.r)
        run.eval_mode = True
    d_gn, promised = promised_gain(run.state.jac, run.state.r, run.n_obs)
    if below_resolution(d_gn, promised, loss_old, loss_trial, pred, s.resolution_gn_tol):
        miss = abs(loss_trial - (loss_old - float(pred)))
        return True, (f"at the loss's resolution: the Gauss-Newton optimum {d_gn:.2g} "
                      f"standard errors away promises {promised:.3g} mm^2, less than the "
                      f"loss missed its prediction by on a step ({miss:.3g} mm^2)")
    if not no_progress(pred, loss_old, run.rejections):
        return None
    near, tiny, settled = stall_conditions(d_gn, loss_old, run.loss_start, run.last_se,
                                           s.stall_gn_tol, s.settle_tol)
    refuted, gn_rise = False, 0.0
    if not (near or tiny or settled):
        taken, loss_gn = _try_gauss_newton(run, it, loss_old)
        if taken:
            return None
        refuted, gn_rise = bool(np.isfinite(loss_gn)), loss_gn - loss_old
    return stall_verdict(d_gn, run.last_se, near, tiny, settled, refuted, gn_rise)


def _max_iter_reason(method: str, iterations: int) -> str:
    """The stop reason of a run that ended at ``max_iter``, before any convergence test of
    ``method`` held (so not converged)."""
    return (f"max_iter: {method} stopped after {iterations} iterations before its "
            "convergence test held")


def lm_drive(full_fn, res_fn, u0, settings, n_obs: int, record) -> DriveResult:
    """Levenberg-Marquardt (:mod:`epvajax.lsq`: Marquardt scaling, Nielsen's damping) with
    the fit's stopping rules (:func:`accepted_step_verdict` after an accepted step;
    :func:`no_progress`, :func:`stall_conditions` and :func:`stall_verdict` after a
    rejected one).

    **Arguments:**

    - `full_fn`: ``u -> (r (N,), J (N, P), ...)``, residuals and Jacobian (further outputs
      ignored).
    - `res_fn`: ``u -> r``, the residuals alone (trial points after the first rejection).
    - `u0`: the start (P,).
    - `settings`: the tolerances ``max_iter, xtol, ftol, se_tol, gn_tol, settle_tol,
      stall_gn_tol, resolution_gn_tol`` (a :class:`FitSettings`).
    - `n_obs`: observed samples (the degrees of freedom are ``n_obs - P``).
    - `record`: ``record(iteration, loss, u, extra)``, at the start and each iterate.

    **Returns:** a :class:`DriveResult` (``first_evaluation_s``: the first ``full_fn`` call,
    compilation included).
    """
    t0 = time.perf_counter()
    r0, jac0 = full_fn(u0)[:2]
    jax.block_until_ready(jac0)
    t_first = time.perf_counter() - t0  # includes the first evaluation
    state = lm_init(u0, r0, jac0)
    record(0, 0.5 * jnp.sum(r0**2), u0, dict(lam=float(state.lam)))
    run = _LMRun(full_fn, res_fn, settings, n_obs, record, state, _loss(r0))
    converged, reason, it = False, None, 0
    while it < settings.max_iter:
        it += 1
        step, pred = lm_propose(run.state)
        r_new, jac_new = run.trial(step)
        loss_old = _loss(run.state.r)
        run.state, rho = lm_update(run.state, step, pred, r_new, jac_new)
        if bool(rho > 1e-4):
            reason_ = _accepted(run, it, step, rho, r_new, loss_old)
            if reason_ is not None:
                converged, reason = True, reason_
                break
        else:
            verdict = _rejected(run, it, pred, loss_old, _loss(r_new))
            if verdict is not None:
                converged, reason = verdict
                break
    if reason is None:
        reason = _max_iter_reason("Levenberg-Marquardt", it)
    return DriveResult(run.state.u, it, converged, reason, t_first)


def optimistix_drive(model, res_fn, u0, settings, record) -> DriveResult:
    """optimistix's Levenberg-Marquardt (rtol = atol = 1e-8) on ``model.residuals_ad``
    (whose derivative is the fit's Jacobian), ``settings.max_iter`` steps at most;
    ``res_fn(u)`` gives the residuals recorded at the start and the end."""
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
    record(0, 0.5 * jnp.sum(res_fn(u0) ** 2), u0)
    sol = optx.least_squares(
        lambda u, m: m.residuals_ad(u), solver, u0, args=model, throw=False,
        max_steps=settings.max_iter,
    )
    u = sol.value
    iterations = int(sol.stats["num_steps"])
    converged = bool(sol.result == optx.RESULTS.successful)
    if converged:
        reason = "optimistix: converged (its rtol = atol = 1e-8 met)"
    elif bool(sol.result == optx.RESULTS.max_steps_reached):
        reason = _max_iter_reason("optimistix", iterations)
    else:
        reason = f"optimistix: did not converge ({optx.RESULTS[sol.result]})"
    record(iterations, 0.5 * jnp.sum(res_fn(u) ** 2), u)
    return DriveResult(u, iterations, converged, reason, 0.0)


def optax_drive(model, u0, settings, record) -> DriveResult:
    """optax's Adam (``settings.method == "adam"``) or SGD at ``settings.learning_rate`` on
    the loss ``0.5 sum r^2`` of ``model.residuals_ad``, ``settings.max_iter`` iterations at
    most; it stops early once the loss changed by at most 1e-6 of its best for 10
    iterations in a row.

    These optimisers have no convergence test of their own (a settled loss is not a tested
    optimum: a small learning rate settles anywhere), so the result is never
    ``converged``; the reason says why it stopped."""
    s = settings
    opt = optax.adam(s.learning_rate) if s.method == "adam" else optax.sgd(s.learning_rate)
    vg = eqx.filter_jit(
        lambda m, u: jax.value_and_grad(lambda v: 0.5 * jnp.sum(m.residuals_ad(v) ** 2))(u)
    )
    u = u0
    ostate = opt.init(u)
    t0 = time.perf_counter()
    loss, g = vg(model, u)
    t_first = time.perf_counter() - t0
    record(0, loss, u)
    best = float(loss)
    calm = 0
    iterations = 0
    for it in range(1, s.max_iter + 1):
        upd, ostate = opt.update(g, ostate, u)
        u = optax.apply_updates(u, upd)
        loss, g = vg(model, u)
        iterations = it
        record(it, loss, u)
        calm = calm + 1 if abs(best - float(loss)) <= 1e-6 * best else 0
        best = min(best, float(loss))
        if calm >= 10:
            break
    if calm >= 10:
        reason = (f"{s.method} has no convergence test: stopped after {iterations} "
                  "iterations with the loss settled (within 1e-6 of its best for 10 "
                  "iterations), not a tested optimum")
    else:
        reason = (f"max_iter: {s.method} stopped after {iterations} iterations; it has no "
                  "convergence test of its own")
    return DriveResult(u, iterations, False, reason, t_first)

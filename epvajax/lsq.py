"""Levenberg-Marquardt with Marquardt scaling and Nielsen's damping update.

Written as optax-style pure functions over a NamedTuple state (``lm_init``, ``lm_propose``,
``lm_update``), so a loop built on it is jit- and scan-ready; the project's least-squares
problems (the bench fit in :mod:`epvajax.fitting`, the exhaust actuator's identification)
all step it. The caller supplies the residuals and the Jacobian.

``lm_propose`` and ``lm_update`` are jitted (one compiled program each per problem shape):
called from a Python loop they would otherwise run op by op, each operation compiled on
its first use and dispatched on every call (about 1.5 s of a default bench fit on 2 CPU
cores); inside a traced loop (``lax.scan``, ``jit``) they inline as before. Their results
equal the unjitted functions' to the last bit or within it (comment in ``lm_propose``).

Why not ``optimistix.LevenbergMarquardt`` by default: on the level-one model it damps with
a multiple of the identity, which is not invariant to the scale of the parameters; on a
4-parameter, 4-cycle fit of noise-free data it took 39-48 steps where this scaled variant
took 5 accepted steps to the same optimum (docs/FITTING.md). It stays selectable as
``method="optimistix"``.

References: D. W. Marquardt (1963), SIAM J. Appl. Math. 11(2) 431-441 (scaling by
diag(J^T J)); H. B. Nielsen (1999), "Damping parameter in Marquardt's method", IMM-REP-1999-05
(the update lambda *= max(1/3, 1 - (2 rho - 1)^3)).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class LMState(NamedTuple):
    """The iterate of Levenberg-Marquardt: the accepted point, its residuals and Jacobian,
    and the damping state (``lam``, Marquardt's factor; ``nu``, its growth after a
    rejection, Nielsen 1999)."""

    u: jnp.ndarray  # current (accepted) point
    r: jnp.ndarray  # residuals at u
    jac: jnp.ndarray  # Jacobian at u, (N, P)
    lam: jnp.ndarray  # damping factor
    nu: jnp.ndarray  # growth factor after a rejection


def lm_init(u, r, jac, lam0=1e-3) -> LMState:
    """The state at the start point ``u`` (P,) with its residuals ``r`` (N,) and Jacobian
    ``jac`` (N, P); ``lam0`` is the initial damping factor (relative to diag(J^T J))."""
    dtype = jnp.result_type(jnp.asarray(u).dtype, float)  # strong, so no retrace later
    return LMState(u, r, jac, jnp.asarray(lam0, dtype), jnp.asarray(2.0, dtype))


@jax.jit
def lm_propose(state: LMState):
    """The damped Gauss-Newton step and its predicted loss reduction."""
    # the transpose materialised, as op by op: fused, XLA folds it into the dot and sums
    # J^T J in another order (the step off in its last bits, and near an optimum a fit's
    # path with it); so the step equals the unjitted one bit for bit on the default fit's
    # shape (15500 x 26; on small ones the solve still differs in the last bit)
    jt = jax.lax.optimization_barrier(state.jac.T)
    a = jt @ state.jac
    g = jt @ state.r
    d = jnp.diag(a)
    d = jnp.maximum(d, 1e-12 * jnp.max(d))
    step = jnp.linalg.solve(a + state.lam * jnp.diag(d), -g)
    predicted = -(g @ step) - 0.5 * step @ (a @ step)
    return step, predicted


@jax.jit
def lm_update(state: LMState, step, predicted, r_new, jac_new) -> tuple[LMState, jnp.ndarray]:
    """Accept or reject the step given the residuals (and Jacobian) at ``u + step``.

    Returns the new state and the gain ratio rho (actual / predicted reduction).
    """
    loss = 0.5 * jnp.sum(state.r**2)
    loss_new = 0.5 * jnp.sum(r_new**2)
    rho = (loss - loss_new) / jnp.maximum(predicted, 1e-300)
    ok = (rho > 1e-4) & jnp.isfinite(loss_new)
    lam_ok = state.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
    new = LMState(
        u=jnp.where(ok, state.u + step, state.u),
        r=jnp.where(ok, r_new, state.r),
        jac=jnp.where(ok, jac_new, state.jac),
        lam=jnp.where(ok, lam_ok, state.lam * state.nu),
        nu=jnp.where(ok, 2.0, 2.0 * state.nu),
    )
    return new, jnp.where(jnp.isfinite(rho), rho, -jnp.inf)

"""A step-size controller that keeps explicit steps inside a stiff mode's stability limit.

Why: the discrete adjoint (and the plain JVP) of an explicit Runge-Kutta step multiplies
the component of the cotangent along an eigenvector of the Jacobian by R(h lambda), the
method's stability function. The state's error estimate does not see a stiff mode whose
state sits at its fixed point (a penalty contact at rest), so the PI controller lets the
steps grow far past the limit |h lambda| ~ 3.3 of Tsit5 on the negative real axis; the
values stay right, but their derivative is multiplied by |R(h lambda)| >> 1 at every such
step. Capping h |lambda| keeps the derivative of the computed trace a derivative of the
solution (docs/MODEL.md "Integration").

The dominant eigenvalue is estimated by power iteration carried across steps: one
Jacobian-vector product of the vector field per step, at the point where the next step
starts, along the previous step's normalised product (E. Hairer and G. Wanner, Solving
Ordinary Differential Equations II, Sec. IV.2, "stiffness detection"; Tsit5's own stages
give no usable estimate at a fixed point, where U_7 - U_6 is rounding). It converges to
the eigenvalue of largest modulus, the one that limits an explicit method's steps.
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

#: Largest h * |lambda| allowed: inside Tsit5's real-axis stability interval (about
#: [-3.3, 0]; |R(-3.0)| = 0.45 for Tsit5, so a stiff cotangent is damped, not amplified).
STABILITY_LIMIT = 3.0
#: A step found to exceed the limit by more than this factor (the estimate lags one step
#: behind a change of regime, such as a contact engaging) is rejected and retried.
REJECT_FACTOR = 1.5


def _start_vector(y):
    """A unit vector with no special direction (not orthogonal to a generic eigenvector)."""
    v = jnp.linspace(1.0, 2.0, y.size, dtype=y.dtype).reshape(y.shape)
    return v / jnp.linalg.norm(v)


class StabilityCap(diffrax.AbstractAdaptiveStepSizeController):
    """``controller``'s steps, capped at ``limit / |lambda|`` with ``|lambda|`` the power
    iteration estimate of the dominant eigenvalue of ``field(t, y, args)``'s Jacobian.

    Steps already taken beyond ``REJECT_FACTOR * limit`` are rejected. Where the cap does
    not bind the step sequence is ``controller``'s, bit for bit. Wrap it in
    ``diffrax.ClipStepSizeController`` for jump times.
    """

    controller: diffrax.PIDController
    field: Callable = eqx.field(static=True)
    limit: float = eqx.field(static=True, default=STABILITY_LIMIT)

    @property
    def rtol(self):
        return self.controller.rtol

    @property
    def atol(self):
        return self.controller.atol

    @property
    def norm(self):
        return self.controller.norm

    def wrap(self, direction):
        return eqx.tree_at(lambda s: s.controller, self, self.controller.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t1, inner = self.controller.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t1, (inner, _start_vector(y0))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order,
                        controller_state):
        inner, v = controller_state
        keep, next_t0, next_t1, jump, inner, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, inner
        )
        rho, v_next = self._estimate(keep, next_t0, t0, y0, y1_candidate, args, v)
        too_big = (t1 - t0) * rho > REJECT_FACTOR * self.limit
        # a rejected step restarts from t0: the inner controller's size, capped, from there
        keep_now = keep & jnp.logical_not(too_big)
        start = jnp.where(keep_now, next_t0, t0)
        dt = jnp.where(keep, next_t1 - next_t0, next_t1 - t0)
        dt = jnp.where(too_big & keep, t1 - t0, dt)
        dt = jnp.minimum(dt, jnp.where(rho > 0.0, self.limit / rho, jnp.inf))
        jump = jump & keep_now
        return keep_now, start, start + dt, jump, (inner, v_next), result

    def _estimate(self, keep, next_t0, t0, y0, y1, args, v):
        """One power iteration at the next step's start: ``(|J v|, J v / |J v|)``."""
        t_at = jnp.where(keep, next_t0, t0)
        y_at = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), y1, y0)
        jv = jax.jvp(lambda u: self.field(t_at, u, args), (y_at,), (v,))[1]
        rho = jnp.linalg.norm(jv)
        ok = jnp.isfinite(rho) & (rho > 0.0)
        v_next = jnp.where(ok, jv / jnp.where(ok, rho, 1.0), v)
        return jax.lax.stop_gradient(jnp.where(ok, rho, 0.0)), jax.lax.stop_gradient(v_next)


__all__ = ["STABILITY_LIMIT", "StabilityCap"]

"""The steps of a reverse-mode solve chosen with a tangent in the error norm.

Why: the stored-step adjoint (:func:`stored_step_solve`) is the exact derivative of the
discrete solve with its steps held. Where diffrax's PI controller lets the steps grow past
a stiff mode's stability limit (the state at a fixed point: its error estimate is about
zero), that derivative is amplified by |R(h lambda)| >> 1 at every step. Forward mode
avoids this by putting the tangents in the error norm (CVODES ``errconS``; the batched
solver's :func:`solve_segments`): a tangent that grows along an unstable mode has a large
local error, so the controller rejects those steps. This module does the same for reverse
mode: the forward pass integrates the state together with k tangents along fixed
directions in the differentiated parameters, with the PI controller's error ratio the
largest of the state's and each tangent's RMS ratio; its accepted steps are recorded and
the backward pass differentiates the discrete solve over exactly those steps (the state
part of a step of the augmented system is the plain Tsit5 step of the state: the tangent
does not feed back).

The directions are relative (``v = x w``, ``w`` a fixed pseudo-random vector of entries of
size 0.5 to 1 and mixed signs, ``max|w| = 1``), so the tangent's size relative to what it
perturbs is 1 and one absolute tolerance serves (CVODES's ``atol / pbar`` with ``pbar`` the
parameter's value; the batched solver's ``_tangent_scale``). One direction (``"one"``) or
one per differentiated scalar (``"each"``, CVODES's choice: every sensitivity in the norm).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._diffrax import diffrax_solve

#: The choices of tangent directions (see the module docstring).
DIRECTIONS = ("one", "each")


def _weights(n, seed=0):
    """n fixed pseudo-random weights with |w| in [0.5, 1], mixed signs, max |w| = 1."""
    rng = np.random.default_rng(seed + 15)
    w = rng.uniform(0.5, 1.0, size=n) * rng.choice([-1.0, 1.0], size=n)
    w[np.argmax(np.abs(w))] = np.sign(w[np.argmax(np.abs(w))])
    return w


def tangent_directions(leaves, kind: str = "one"):
    """The tangent directions in the differentiated leaves ``leaves`` (a list of arrays):
    a list of k lists like ``leaves`` (k = 1 for ``"one"``, the number of scalars for
    ``"each"``). Direction entries are ``x w`` (``w`` where ``x`` is 0)."""
    if kind not in DIRECTIONS:
        raise ValueError(f"held-step directions must be one of {DIRECTIONS}, got {kind!r}")
    sizes = [int(np.prod(np.shape(x))) for x in leaves]
    n = sum(sizes)
    w = _weights(n)
    rows = [w] if kind == "one" else [w[i] * np.eye(n)[i] for i in range(n)]
    out = []
    for row in rows:
        parts, at = [], 0
        for x, m in zip(leaves, sizes):
            wi = jnp.asarray(row[at:at + m].reshape(np.shape(x)), dtype=jnp.result_type(x))
            scale = jax.lax.stop_gradient(jnp.where(x == 0, 1.0, x))
            parts.append(wi * scale)
            at += m
        out.append(parts)
    return out


def _rms(x):
    return jnp.sqrt(jnp.mean(x**2))


def _max_norm(scaled):
    """The error ratio of the augmented state ``(u, S)``: the larger of the state's RMS
    ratio and the worst tangent's (S has the tangents on its leading axis)."""
    u_err, s_err = scaled
    tangents = jax.vmap(_rms)(s_err) if s_err.shape[0] else jnp.zeros(1)
    return jnp.maximum(_rms(u_err), jnp.max(tangents))


def _augmented_field(field_t, merge):
    """``(t, (u, S), (args, diff, V)) -> (f, S')``: the field and its JVPs along the k
    directions ``V`` (each a list like the differentiated leaves ``diff``); ``merge(diff)``
    rebuilds the field's ``args`` from them."""

    def field(t, y, a):
        u, s = y
        diff, dirs = a

        def f(uu, dd):
            return field_t(t, uu, merge(dd))

        def one(sk, vk):
            return jax.jvp(f, (u, diff), (sk, vk))

        fu, sd = jax.vmap(one, out_axes=(None, 0))(s, dirs)
        return fu, sd

    return field


def held_steps_solve(field_t, merge, diff, u0, t1, ts, jump_ts, rtol, atol, max_steps,
                     kind: str = "one"):
    """diffrax's Tsit5 solve of ``field_t(t, u, merge(diff))`` from 0 to ``t1`` with the
    tangents along :func:`tangent_directions` (``kind``) in the error norm, clipped to the
    jump times, saving at ``ts``, at ``t1`` and at every accepted step.

    Returns ``(us, u_end, ustep, tstep, result, num_steps, num_accepted)``: the state part
    of the saved values (``us`` (len(ts), n), ``u_end`` (n,), ``ustep`` (max_steps, n)),
    the step end times (max_steps,) and diffrax's counts. Only the recorded steps matter to
    the backward pass; the values are those of this (finer) solve.
    """
    dirs = tangent_directions(diff, kind)
    stacked = [jnp.stack([d[i] for d in dirs]) for i in range(len(diff))]
    s0 = jnp.zeros((len(dirs),) + u0.shape, u0.dtype)
    sol = diffrax_solve(_augmented_field(field_t, merge), (list(diff), stacked), (u0, s0), t1,
                        ts, jump_ts, rtol, atol, max_steps, steps=True, norm=_max_norm)
    (us, _), (uend, _), (ustep, _) = sol.ys
    return (us, uend[-1], ustep, sol.ts[2], sol.result._value, sol.stats["num_steps"],
            sol.stats["num_accepted_steps"])


__all__ = ["DIRECTIONS", "held_steps_solve", "tangent_directions"]

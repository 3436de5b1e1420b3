"""One ``diffrax.diffeqsolve`` of a vector field, set up once for every solve that needs it.

The plain trace (``simulate``), the stored-step adjoint's forward pass (``_adjoint``) and
the held-steps forward pass with tangents in the error norm (``_held_steps``) all solve
with this: Tsit5, PI step control clipped to the solenoid edges, the same first step and
save-at layout, so that their steps differ only where their error norms do.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp

from ._stiffness import StabilityCap


def diffrax_solve(field_t, args, u0, t1, ts, jump_ts, rtol, atol, max_steps, *, steps=False,
                  t0=0.0, adjoint=None, stability_cap=False, norm=None):
    """One ``diffrax.diffeqsolve`` of ``field_t(t, u, args)``: Tsit5, PI steps (pcoeff 0.4,
    icoeff 0.3) clipped to the jump times ``jump_ts``, from ``t0`` to ``t1`` with first
    step 1e-6, saving at ``ts``, at ``t1`` and (``steps``) at every accepted step.

    ``stability_cap``: also keep h |lambda| within Tsit5's stability limit
    (:class:`StabilityCap`; the steps for derivatives). ``adjoint`` is diffrax's (default
    ``RecursiveCheckpointAdjoint``); failures do not raise (``throw=False``: see
    ``sol.result``). ``norm``: the controller's error norm (default diffrax's RMS norm).
    Returns the ``diffrax.Solution``; ``sol.ys`` is ``(at ts, at t1[, at the steps])``.

    ``diffrax.BacksolveAdjoint`` (the continuous adjoint, integrated backward with its own
    error control) takes no ``SubSaveAt``: its solve saves at ``ts`` and ``t1`` in one
    ``SaveAt(ts=...)``, split into the same two outputs (without ``steps``).
    """
    if isinstance(adjoint, diffrax.BacksolveAdjoint):
        if steps:
            raise ValueError("BacksolveAdjoint cannot save every step")
        both = jnp.concatenate([ts, jnp.reshape(t1, (1,)).astype(ts.dtype)])
        sol = _diffeqsolve(field_t, args, u0, t0, t1, jump_ts, rtol, atol, max_steps,
                           diffrax.SaveAt(ts=both), adjoint, stability_cap, norm)
        return eqx.tree_at(lambda s: s.ys, sol, (sol.ys[:-1], sol.ys[-1:]))
    subs = [diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]
    if steps:
        subs.append(diffrax.SubSaveAt(steps=True))
    return _diffeqsolve(field_t, args, u0, t0, t1, jump_ts, rtol, atol, max_steps,
                        diffrax.SaveAt(subs=subs), adjoint, stability_cap, norm)


def _diffeqsolve(field_t, args, u0, t0, t1, jump_ts, rtol, atol, max_steps, saveat, adjoint,
                 stability_cap, norm):
    kw = {} if norm is None else {"norm": norm}
    pid = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.4, icoeff=0.3, **kw)
    if stability_cap:
        pid = StabilityCap(pid, field_t)
    controller = diffrax.ClipStepSizeController(pid, jump_ts=jump_ts)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(field_t),
        diffrax.Tsit5(),
        t0,
        t1,
        dt0=1e-6,
        y0=u0,
        args=args,
        saveat=saveat,
        stepsize_controller=controller,
        adjoint=diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
        max_steps=max_steps,
        throw=False,
    )


__all__ = ["diffrax_solve"]

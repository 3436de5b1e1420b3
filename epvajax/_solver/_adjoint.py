"""Reverse mode through diffrax's Tsit5 by the discrete adjoint of its recorded steps.

``simulate(..., adjoint="reverse")`` differentiates this. The forward pass is the same
``diffrax.diffeqsolve`` (Tsit5, PI step control, the solenoid edges as jump times) as the
plain solve, and it also saves every accepted step (``SubSaveAt(steps=True)``: the step's
end time and state, a (max_steps, n) buffer). The backward pass then runs over the steps
from the last to the first and pulls the cotangent back through each one with ``jax.vjp``
of the Tsit5 step map (its seven stages, the update and the dense output), with the step
sizes held as the forward pass chose them. This is discretise-then-optimise: the gradient
is that of the computed trace, to rounding, like diffrax's ``RecursiveCheckpointAdjoint``,
but with every step stored there is no recomputation from checkpoints, and each step's
vector-field VJP is taken only with respect to the inputs that are being differentiated
(``custom_vjp`` with symbolic zeros: a loss in four parameters pays for four, not for the
60 leaves of :class:`epvajax.Params`). The cost is measured in ``benchmarks/level_one.py``.

Sample times: sample j at t_j lies in the step (t0_n, t1_n] that contains it and is the
Tsit5 dense output y_n + sum_i b_i(theta_j) h_n k_i, theta_j = (t_j - t0_n) / h_n. Its
cotangent is linear in the stage increments h_n k_i, so the per-step sums
sum_j b_i(theta_j) g_j are gathered before the loop with one segment sum.

Switching times: a step that ends on a solenoid edge has t1 = edge (diffrax stops one ulp
before it); every other step has a fixed size, so t1 = t0 + h. Carrying the cotangent of
the step times through these two relations gives the derivative with respect to the edges
(``drive.lag``, ``drive.on_time``, ``drive.period``), the same discrete sensitivity the
batched solver propagates in forward mode. Sample times themselves are not differentiated
(the samples past the end of the run, clamped to it, are masked in the trace).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from ._diffrax import diffrax_solve
from ._held_steps import held_steps_solve
from ._tableau import A_PAD, dense_weights

_DENSE_DERIV = jax.vmap(jax.jacfwd(dense_weights))


def _stages(field, u0, h):
    """Tsit5's stage inputs U_i and stage increments h k_i = h f(U_i), i = 1..7.

    U_i = u0 + sum_m a_im h k_m; Tsit5's last row of ``a`` is its ``b``, so U_7 is the new
    state u1 (first same as last). Unrolled: the forward stages fuse well.
    """
    us, kk = [], []
    for i in range(7):
        ui = u0
        for m in range(i):
            if A_PAD[i, m] != 0.0:
                ui = ui + A_PAD[i, m] * kk[m]
        us.append(ui)
        kk.append(h * field(ui))
    return jnp.stack(us), jnp.stack(kk)


def _step_vjp(field_vjp, us, kk, h, u1_bar, k_bar, theta_bar):
    """Pull (u1_bar, k_bar) back through one Tsit5 step whose stages were ``(us, kk)``.

    ``field_vjp(u, v) -> (u_bar, theta_bar)`` is the VJP of the vector field at ``u``
    (``theta_bar`` the cotangent of the differentiated parameters, a pytree like
    ``theta_bar`` given, to which it is added). Returns ``(u0_bar, h_bar, theta_bar)``.
    In reverse order of :func:`_stages`: the cotangent of h k_i is its direct part
    ``k_bar[i]`` plus sum_{j > i} a_ji U_j_bar, and U_i_bar is the field's pull-back of
    h times it (plus ``u1_bar`` for U_7 = u1). One copy of the field's VJP in a loop over
    the stages: unrolled, the compiled pull-back of one step is many times larger, slower
    to compile and slower to run.
    """
    at = jnp.asarray(A_PAD.T)

    def stage(j, c):
        i = 6 - j
        ubars, th = c
        ki_bar = k_bar[i] + jnp.sum(at[i][:, None] * ubars, axis=0)
        ui_bar, th_i = field_vjp(us[i], h * ki_bar)
        ui_bar = ui_bar + (i == 6) * u1_bar
        th = jax.tree_util.tree_map(jnp.add, th, th_i)
        return ubars.at[i].set(ui_bar), th

    ubars, th = jax.lax.fori_loop(0, 7, stage, (jnp.zeros_like(us), theta_bar))
    k_all = k_bar + jnp.sum(at[:, :, None] * ubars[None], axis=1)
    return jnp.sum(ubars, axis=0), jnp.sum(k_all * kk) / h, th


def _split(tree, perturbed):
    """The perturbed leaves of ``tree`` (a list), a function putting values for them back
    into ``tree``, and one building the cotangent tree (those values, None elsewhere)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    flags = jax.tree_util.tree_leaves(perturbed)
    idx = [i for i, f in enumerate(flags) if f]

    def put(diff, fill):
        full = list(fill)
        for i, v in zip(idx, diff):
            full[i] = v
        return jax.tree_util.tree_unflatten(treedef, full)

    return ([leaves[i] for i in idx], lambda diff: put(diff, leaves),
            lambda diff: put(diff, [None] * len(leaves)))


def _value(x):
    """The values of a pytree of ``custom_vjp`` inputs (with ``symbolic_zeros``)."""
    return jax.tree_util.tree_map(lambda p: p.value, x)


def _flags(x):
    """Whether each leaf of a pytree of ``custom_vjp`` inputs is differentiated."""
    return jax.tree_util.tree_map(lambda p: p.perturbed, x)


@functools.cache
def stored_step_solve(field_t, field_seg, segment_arg, max_steps: int,
                      stability_cap: bool = False, held_steps: str | None = None):
    """Build ``solve(params, drive, u0, ts, edges, t1, rtol, atol) -> (us, u_end, result,
    num_steps)``, one diffrax solve from 0 to ``t1`` with the ``edges`` as jump times.

    - `field_t(t, u, (params, drive))`: the scaled vector field, time-dependent through
      the solenoid commands (what diffrax integrates).
    - `field_seg(u, (params, drive), cmd)`: the same field with the commands of the segment
      given (what the backward pass differentiates; equal to ``field_t`` inside a segment).
    - `segment_arg(ts, (params, drive))`: the ``cmd`` argument of ``field_seg`` at the
      times ``ts`` (one row per time; the backward pass evaluates it at each step's
      midpoint).

    ``us`` are the scaled states at ``ts`` (in [0, t1]), ``u_end`` the scaled state at
    ``t1``. Differentiable in reverse mode with respect to ``params``, ``drive``, ``u0``,
    ``edges`` and ``t1``; ``max_steps`` bounds the accepted and rejected steps.

    ``stability_cap`` (off by default): the forward pass of a differentiated call steps
    with :class:`StabilityCap`, so the recorded steps, and the discrete adjoint over them,
    stay inside Tsit5's stability limit; its values are those of that solve.
    Undifferentiated calls are the plain solve. Off by default because on the level-one
    model it is not uniformly better: it removes the blow-up at loose tolerances, but at
    the default tolerance it moved some components further from the derivative
    (docs/MODEL.md "Integration").

    ``held_steps`` (None by default; ``"one"`` or ``"each"``): the forward pass of a
    differentiated call integrates the state with tangents along fixed directions in the
    differentiated parameters and drive leaves in the error norm (``_held_steps``, CVODES
    ``errconS`` as in forward mode), and the backward pass differentiates the discrete
    solve over the steps it accepted; its values are those of that solve. Without
    differentiated parameter or drive leaves it is the plain forward pass; with them it
    takes the place of ``stability_cap``.
    """

    def primal(params, drive, u0, ts, edges, t1, rtol, atol):
        sol = diffrax_solve(field_t, (params, drive), u0, t1, ts, edges, rtol, atol, max_steps)
        us, uend = sol.ys
        return us, uend[-1], sol.result._value, sol.stats["num_steps"]

    solve = jax.custom_vjp(primal)

    def fwd(params, drive, u0, ts, edges, t1, rtol, atol):
        flags = (_flags(params), _flags(drive), u0.perturbed, (edges.perturbed, t1.perturbed))
        params, drive, u0 = _value(params), _value(drive), u0.value
        ts, edges, t1, rtol, atol = ts.value, edges.value, t1.value, rtol.value, atol.value
        steps = _forward_steps(field_t, params, drive, flags, u0, t1, ts, edges, rtol, atol,
                               max_steps, stability_cap, held_steps)
        us, uend, ustep, tstep, result, nsteps, naccepted = steps
        out = (us, uend, result, nsteps)
        return out, (flags, params, drive, u0, ts, edges, t1, tstep, ustep, naccepted)

    def bwd(res, cts):
        flags, params, drive, u0, ts, edges, t1, tstep, ustep, nsteps = res
        p_flags, d_flags, u0_flag, (e_flag, t1_flag) = flags
        with_times = e_flag or t1_flag
        us_bar, uend_bar = _output_cotangents(cts, ts, u0)
        all_edges = jnp.concatenate([edges, jnp.reshape(t1, (1,))])
        t0s, t1s, u0s, hs, cmds = _step_table(
            segment_arg, params, drive, u0, tstep, ustep, nsteps, max_steps
        )
        edge_idx, near = _edge_of_step(all_edges, t1s)
        g = _sample_cotangents(ts, t0s, t1s, hs, us_bar, nsteps, max_steps, with_times)
        diff_p, merge_p, cot_p = _split(params, p_flags)
        diff_d, merge_d, cot_d = _split(drive, d_flags)
        steps = (u0s, cmds, hs, edge_idx, near)
        pull_back = functools.partial(
            _pull_back_step, field_seg, (diff_p, merge_p, diff_d, merge_d), steps, g,
            with_times,
        )
        zeros_p = [jnp.zeros_like(x) for x in diff_p]
        zeros_d = [jnp.zeros_like(x) for x in diff_d]
        carry = (nsteps - 1, uend_bar, jnp.zeros((), u0.dtype), zeros_p, zeros_d,
                 jnp.zeros_like(all_edges))
        _, lam, _, gp, gd, ge = jax.lax.while_loop(lambda c: c[0] >= 0, pull_back, carry)

        p_bar, d_bar = cot_p(gp), cot_d(gd)
        e_bar = t1_bar = None
        if e_flag:
            e_bar = ge[:-1]
        if t1_flag:
            t1_bar = ge[-1]
        return p_bar, d_bar, (lam if u0_flag else None), None, e_bar, t1_bar, None, None

    solve.defvjp(fwd, bwd, symbolic_zeros=True)
    return solve


def _forward_steps(field_t, params, drive, flags, u0, t1, ts, edges, rtol, atol, max_steps,
                   stability_cap, held_steps):
    """The differentiated call's forward pass: ``(us, u_end, ustep, tstep, result,
    num_steps, num_accepted)``, from diffrax's solve (plain or stability-capped) or, with
    ``held_steps``, from :func:`held_steps_solve` over the differentiated leaves."""
    diff_p, merge_p, _ = _split(params, flags[0])
    diff_d, merge_d, _ = _split(drive, flags[1])
    if held_steps is not None and (diff_p or diff_d):
        n_p = len(diff_p)

        def merge(diff):
            return merge_p(diff[:n_p]), merge_d(diff[n_p:])

        return held_steps_solve(field_t, merge, diff_p + diff_d, u0, t1, ts, edges, rtol,
                                atol, max_steps, held_steps)
    sol = diffrax_solve(
        field_t, (params, drive), u0, t1, ts, edges, rtol, atol, max_steps, steps=True,
        stability_cap=stability_cap,
    )
    us, uend, ustep = sol.ys
    return (us, uend[-1], ustep, sol.ts[2], sol.result._value, sol.stats["num_steps"],
            sol.stats["num_accepted_steps"])


def _output_cotangents(cts, ts, u0):
    """The cotangents of the sampled states and of the end state, zeros where symbolic."""
    us_bar, uend_bar = cts[0], cts[1]
    n = u0.shape[0]
    if isinstance(us_bar, SymbolicZero):
        us_bar = jnp.zeros((ts.shape[0], n), dtype=u0.dtype)
    if isinstance(uend_bar, SymbolicZero):
        uend_bar = jnp.zeros((n,), dtype=u0.dtype)
    return us_bar, uend_bar


def _step_table(segment_arg, params, drive, u0, tstep, ustep, nsteps, max_steps):
    """The recorded steps as ``(t0s, t1s, u0s, hs, cmds)``: start and end time, start
    state, size and segment commands (at the step's midpoint) of step m. Past ``nsteps``
    they are padding (end time inf, size 1)."""
    live = jnp.arange(max_steps) < nsteps
    t1s = jnp.where(live, tstep, jnp.inf)
    t0s = jnp.concatenate([jnp.zeros(1, t1s.dtype), t1s[:-1]])
    u0s = jnp.concatenate([u0[None], ustep[:-1]])
    mids = jnp.where(live, 0.5 * (t0s + t1s), 0.0)
    cmds = segment_arg(mids, (params, drive))
    hs = jnp.where(live, t1s - t0s, 1.0)
    return t0s, t1s, u0s, hs, cmds


def _edge_of_step(all_edges, t1s):
    """The edge nearest each step's end and whether the step ends on it (diffrax ends such
    a step one ulp before the edge). A sorted search: O(steps log edges) in memory and
    time. Returns ``(edge_idx, near)``."""
    order = jnp.argsort(all_edges)
    sorted_edges = all_edges[order]
    hi = jnp.clip(jnp.searchsorted(sorted_edges, t1s), 0, all_edges.shape[0] - 1)
    lo = jnp.maximum(hi - 1, 0)
    pick = jnp.where(jnp.abs(t1s - sorted_edges[lo]) <= jnp.abs(t1s - sorted_edges[hi]),
                     lo, hi)
    edge_idx = order[pick]
    dist = jnp.abs(t1s - all_edges[edge_idx])
    near = dist <= 1e-14 * jnp.maximum(jnp.abs(all_edges[edge_idx]), 1e-9)
    return edge_idx, near


def _sample_cotangents(ts, t0s, t1s, hs, us_bar, nsteps, max_steps, with_times):
    """The sample cotangents gathered per step (see the module docstring).

    Returns ``(g_direct, g_k, g_t0, g_t1)``: per step, the sum of the cotangents of its
    samples (max_steps, n), their sums weighted by the dense-output weights b_i(theta_j)
    (max_steps, 7, n), and (``with_times``, else None) those weighted by the derivatives
    of b_i(theta_j) with respect to the step's start and end times.
    """
    step_of = jnp.clip(jnp.searchsorted(t1s, ts, side="left"), 0, nsteps - 1)
    theta = (ts - t0s[step_of]) / hs[step_of]
    w = dense_weights(theta)  # (7, n_samples)
    g_direct = jax.ops.segment_sum(us_bar, step_of, num_segments=max_steps)
    g_k = jax.ops.segment_sum(
        w.T[:, :, None] * us_bar[:, None, :], step_of, num_segments=max_steps
    )  # (max_steps, 7, n)
    if not with_times:
        return g_direct, g_k, None, None
    dw = _DENSE_DERIV(theta)  # (n_samples, 7)
    h_j = hs[step_of]
    g_t0 = jax.ops.segment_sum(
        (dw * ((theta - 1.0) / h_j)[:, None])[:, :, None] * us_bar[:, None, :],
        step_of, num_segments=max_steps,
    )
    g_t1 = jax.ops.segment_sum(
        (dw * (-theta / h_j)[:, None])[:, :, None] * us_bar[:, None, :],
        step_of, num_segments=max_steps,
    )
    return g_direct, g_k, g_t0, g_t1


def _pull_back_step(field_seg, split, steps, g, with_times, carry):
    """One step of the backward loop: pull the cotangent of step m's end back to its start.

    ``split`` holds the differentiated leaves of params and drive and how to merge them
    back (:func:`_split`); ``steps`` the step table (start states, commands, sizes, nearest
    edge and whether the step ends on it), ``g`` the per-step sample cotangents. The carry
    is ``(m, lambda, t_bar, gp, gd, ge)``: the step, the state cotangent, the cotangent of
    the step's end time, and the accumulated parameter, drive and edge cotangents. A step
    ending on an edge passes its end-time cotangent to that edge (t1 = edge), any other to
    its start time (t1 = t0 + h).
    """
    diff_p, merge_p, diff_d, merge_d = split
    u0s, cmds, hs, edge_idx, near = steps
    g_direct, g_k, g_t0, g_t1 = g
    m, lam, t_bar, gp, gd, ge = carry
    u_start, cmd = u0s[m], cmds[m]
    h = hs[m]

    def f(u, dp, dd):
        return field_seg(u, (merge_p(dp), merge_d(dd)), cmd)

    def field_vjp(u, v):
        _, vjp = jax.vjp(f, u, diff_p, diff_d)
        u_bar, dp_bar, dd_bar = vjp(v)
        return u_bar, (dp_bar, dd_bar)

    us, kk = _stages(lambda u: f(u, diff_p, diff_d), u_start, h)
    u_bar, h_bar, (gp, gd) = _step_vjp(field_vjp, us, kk, h, lam, g_k[m], (gp, gd))
    if with_times:
        t0_bar = -h_bar + jnp.sum(g_t0[m] * kk)
        t1_bar = h_bar + jnp.sum(g_t1[m] * kk) + t_bar
        on_edge = near[m]
        ge = ge.at[edge_idx[m]].add(jnp.where(on_edge, t1_bar, 0.0))
        t_bar = t0_bar + jnp.where(on_edge, 0.0, t1_bar)
    return m - 1, u_bar + g_direct[m], t_bar, gp, gd, ge


__all__ = ["stored_step_solve"]

"""A batched, segment-aware Tsit5 integrator for many operating points at once.

Why this exists beside diffrax: ``jax.vmap`` of ``diffrax.diffeqsolve`` runs a batched
``while_loop`` whose carry (state, solver and controller state, and the whole saved-output
buffer) is selected lane by lane at every step, with the batch axis first; for a small
model that costs more than the vector field itself (``benchmarks/level_one.py`` measures
it). This module solves a batch of independent problems in one ``lax.while_loop`` with a
scalar predicate: every lane keeps its own time, step size and controller state, the state
is held batch-last ``(n, B)``, and output samples are scattered into the buffer in place
(no per-step select of the buffer).

It is the same method as ``diffrax.Tsit5`` with ``diffrax.PIDController`` (the same Butcher
tableau, imported from diffrax, the same dense output and the same PI step rule with
``factor`` non-differentiable), and ``tests/test_batched.py`` checks it against diffrax. It is
forward-differentiable (``jax.jvp``/``jax.jacfwd``; ``lax.while_loop`` has no reverse rule:
reverse mode goes through diffrax and :func:`stored_step_solve`). For one lane and up to
``MAX_COMPONENT_TANGENTS`` tangents the derivative is integrated with the state held
component by component (``solve_segments(..., field_terms=...)``, :class:`_Components`).

The structure follows diffrax's split of the solver step from the step-size controller: a
state layout (:class:`_Block`, :class:`_Components`: the few operations that differ between
one ``(n, B)`` block and a tuple of n arrays), the Tsit5 step (:func:`_tsit5_step`), the
error ratio (:func:`_error_ratio`), the PI rule (:func:`_pi_step_size`), the edge handling
(:func:`_clip_to_edge`) and the sampling of the output grid (:func:`_scatter_samples`).

Segments: each lane's time axis is cut at known edges (solenoid switches, period ends); the
vector field in a segment is given the segment's solenoid commands explicitly, no step
straddles an edge, and a step that reaches an edge ends exactly on it. Because the edge
times enter the arithmetic (the last step of a segment is ``edge - t``), forward-mode
derivatives with respect to switching times (``drive.lag``, ``drive.on_time``) are
propagated: for this piecewise-autonomous field they converge to the exact sensitivity
``Phi(T, t_e) (f_before - f_after)`` at each edge.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from ._tableau import (
    A_PAD,
    B_ERR,
    B_SOL,
    ERROR_ORDER,
    FACTOR_MAX,
    FACTOR_MIN,
    RESULT_MAX_STEPS,
    RESULT_OK,
    SAFETY,
    dense_weights,
)

#: Most tangents integrated in the component layout: the tangents of one lane's stages of
#: one component, n x 7 doubles, stay within XLA:CPU's 512-byte sequential limit up to
#: n = 9; beyond, the block layout is the faster one.
MAX_COMPONENT_TANGENTS = 9


def solve_segments(
    field,
    y0,
    edges,
    lane_args,
    seg_args,
    n_samples: int,
    dt: float,
    *,
    rtol: float,
    atol: float,
    max_steps: int,
    dt0: float = 1e-6,
    block: int = 16,
    save=None,
    field_terms=None,
):
    """Integrate B independent problems over their segments, sampling a uniform grid.

    **Arguments:**

    - `field`: ``field(y, lane_arg, seg_arg) -> dy/dt`` for ONE lane (``y`` of shape
      (n,)); it is vmapped over the batch here. It must not depend on time except through
      ``seg_arg`` (the model is autonomous between edges).
    - `y0`: initial states, shape (B, n), at time ``edges[:, 0]``.
    - `edges`: non-decreasing segment edges per lane, shape (B, S + 1); the solve runs from
      ``edges[:, 0]`` to ``edges[:, -1]``. Zero-length segments are allowed.
    - `lane_args`: a pytree whose leaves have shape (B, ...): each lane's fixed arguments
      (e.g. its parameters and drive).
    - `seg_args`: a pytree whose leaves have shape (B, S, ...): the argument of ``field``
      in each segment (e.g. the solenoid commands).
    - `n_samples`, `dt`: the output grid ``t_j = edges[:, 0] + j dt``, j < n_samples.
      Samples past a lane's end hold extrapolated values: mask them.
    - `rtol`, `atol`: tolerances of the RMS error norm (on the state as given).
    - `max_steps`: step budget per lane (accepted and rejected steps).
    - `dt0`: the first step size tried (s).
    - `block`: most samples one step may cover (the step is capped to keep it).
    - `save`: optional tuple of state indices to sample (default all); ``ys`` then has
      ``len(save)`` columns in that order (less memory traffic when few are needed).
    - `field_terms`: optional, the same field term by term (a tuple of n scalars in and
      out). For one lane (B = 1) the forward-mode derivative (``jax.jvp``/``jax.jacfwd``)
      then integrates in the component layout (:class:`_Components`, up to
      ``MAX_COMPONENT_TANGENTS`` tangents); the values are the block solve's, bit for bit.

    **Returns:** ``(ys, y_end, result, num_steps)``: ``ys`` (B, n_samples, n),
    ``y_end`` (B, n), ``result`` (B,) int (0 ok, 1 step budget exhausted), ``num_steps``
    (B,) int.
    """
    y0 = jnp.asarray(y0, dtype=jnp.float64)
    edges = jnp.asarray(edges, dtype=jnp.float64)
    # Everything traced is an argument (a custom_jvp must not close over tracers).
    config = dict(n_samples=n_samples, max_steps=max_steps, block=block, save=save)
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    args = (y0, edges, lane_args, seg_args, f64(rtol), f64(atol), f64(dt), f64(dt0))
    if field_terms is None or y0.shape[0] != 1:
        return _solve(field, False, *args, **config)
    return _solve_with_component_tangents(field, field_terms, args, config)


def _solve_with_component_tangents(field, field_terms, args, config):
    """``_solve(field, False, *args)`` whose JVP integrates the tangents in the layout
    :func:`_tangents` picks (a ``custom_jvp`` with symbolic zeros).

    The values come from the block solve (as without derivatives; under ``jax.jacfwd``
    they are unused and XLA drops that solve). Values apart also keep ``jax.linearize``
    working: the ``custom_vmap`` call has no partial-evaluation rule, so it must produce
    no value that linearize needs to know.
    """

    @jax.custom_jvp
    def solve(*a):
        return _solve(field, False, *a, **config)

    def solve_jvp(primals, tangents):
        leaves, tree = jax.tree_util.tree_flatten(primals)
        t_leaves = jax.tree_util.tree_leaves(
            tangents, is_leaf=lambda x: isinstance(x, SymbolicZero)
        )
        live = [
            k for k, tl in enumerate(t_leaves)
            if not isinstance(tl, SymbolicZero) and tl.dtype != jax.dtypes.float0
        ]
        dead = [k for k in range(len(leaves)) if k not in live]

        def of_live(components, xs, others):
            full = [None] * len(leaves)
            for k, x in zip(live, xs):
                full[k] = x
            for k, x in zip(dead, others):
                full[k] = x
            return _solve(field_terms if components else field, components,
                          *jax.tree_util.tree_unflatten(tree, full), **config)

        primal_out = _solve(field, False, *primals, **config)
        t_out = _tangents(of_live, [leaves[k] for k in live], [t_leaves[k] for k in live],
                          [leaves[k] for k in dead])
        return primal_out, t_out

    solve.defjvp(solve_jvp, symbolic_zeros=True)
    return solve(*args)


def _tangents(fn, primals, tangents, others):
    """The tangent outputs of ``jax.jvp(lambda p: fn(components, p, others), (primals,),
    (tangents,))``, in the layout that pays for the number of tangents.

    ``jax.jacfwd`` batches the tangents (``vmap``); the ``custom_vmap`` rule sees how many
    and picks the component layout for up to ``MAX_COMPONENT_TANGENTS`` (one tangent, as in
    ``jax.jvp``, too), the block layout beyond or when the primals are batched as well
    (``vmap`` over runs: the batch widens every array). Everything traced is an argument
    (a ``custom_vmap`` function must not close over tracers).
    """

    def run(components, p, t, o):
        return jax.jvp(lambda q: fn(components, q, o), (p,), (t,))[1]

    @jax.custom_batching.custom_vmap
    def tangent_out(primals, tangents, others):  # one tangent
        return run(True, primals, tangents, others)

    @tangent_out.def_vmap
    def tangent_out_batched(axis_size, in_batched, primals, tangents, others):
        p_batched, t_batched, o_batched = in_batched
        any_p = any(jax.tree_util.tree_leaves((p_batched, o_batched)))
        components = axis_size <= MAX_COMPONENT_TANGENTS and not any_p
        axes = lambda flags: [0 if b else None for b in flags]  # noqa: E731
        out = jax.vmap(
            lambda p, t, o: run(components, p, t, o),
            in_axes=(axes(p_batched), axes(t_batched), axes(o_batched)),
        )(primals, tangents, others)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return tangent_out(primals, tangents, others)


# ----------------------------------------------------------------------------- layouts


class _Block:
    """The state of B lanes as one ``(n, B)`` block, the field on vectors (vmapped with the
    batch last). Without tangents the faster layout: the field's output is one fused kernel.
    Stages are ``(7, n, B)``."""

    def batch_field(self, field):
        """``field`` for one lane, vmapped to ``(y (n, B), lane_args, seg_arg) -> (n, B)``."""
        return jax.vmap(field, in_axes=(1, 0, 0), out_axes=1)

    def call(self, batched_field, y, lane_args, seg_arg):
        """The batched field at the state ``y`` of this layout."""
        return batched_field(y, lane_args, seg_arg)

    def unstack(self, y):
        """``(B, n)`` states into this layout."""
        return y.T

    def stack(self, y):
        """This layout's state as one ``(n, B)`` array."""
        return y

    def lanewise(self, m):
        """A ``(B,)`` mask or factor, shaped to act on one component of the state."""
        return m[None, :]

    def combine(self, w, kk):
        """sum_j w[j] kk[j] over the 7 stages."""
        return jnp.tensordot(w, kk, axes=1)

    def each(self, fn, *xs):
        """``fn`` applied to the state-shaped arguments (all components at once)."""
        return fn(*xs)

    def error_norm(self, y, y_new, y_err, rtol, atol):
        """RMS of the error estimate scaled by ``atol + rtol max(|y|, |y_new|)`` per lane,
        and the lanes whose new state is not finite (their old state is the scale)."""
        bad = jnp.any(~jnp.isfinite(y_new), axis=0)
        y_cmp = jnp.where(bad[None, :], y, y_new)
        scale = atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y_cmp))
        return bad, jnp.sqrt(jnp.mean((y_err / scale) ** 2, axis=0))

    def dense(self, y, kk, h, w, cols):
        """Dense output y + h sum_i b_i(theta) k_i of the components ``cols`` at the
        weights ``w`` (7, B, block); returns (B, block, len(cols))."""
        return y[cols].T[:, None, :] + h[:, None, None] * jnp.einsum(
            "ibk,inb->bkn", w, kk[:, cols]
        )


class _Components(_Block):
    """The state of B lanes as a tuple of n arrays ``(B,)``, stages ``(7, B)`` each, the
    field on tuples (vmapped over the batch first).

    Why: on XLA:CPU a loop body whose every buffer is at most 512 bytes runs its kernels one
    after the other in the calling thread; one larger buffer anywhere in the body switches
    the whole body to the asynchronous executor, whose bookkeeping costs tens of nanoseconds
    per kernel. A vector field of a few hundred tiny kernels under a few forward-mode
    tangents of one lane keeps every buffer small in this layout (up to
    ``MAX_COMPONENT_TANGENTS``). Its trajectory rounds differently from the block layout's,
    so only the tangents come from it.
    """

    def batch_field(self, field):
        return jax.vmap(field, in_axes=(0, 0, 0), out_axes=0)

    def call(self, batched_field, y, lane_args, seg_arg):
        return tuple(batched_field(tuple(y), lane_args, seg_arg))

    def unstack(self, y):
        return tuple(y[:, c] for c in range(y.shape[1]))

    def stack(self, y):
        return jnp.stack(y)

    def lanewise(self, m):
        return m

    def combine(self, w, kk):
        """sum_j w[j] kk[j], unrolled (fusible); ``kk`` (7, B[, ...])."""
        acc = w[0] * kk[0]
        for j in range(1, 7):
            acc = acc + w[j] * kk[j]
        return acc

    def each(self, fn, *xs):
        """``fn`` applied component by component."""
        return tuple(fn(*x) for x in zip(*xs))

    def error_norm(self, y, y_new, y_err, rtol, atol):
        bad = jnp.zeros(y[0].shape, dtype=bool)
        for yc in y_new:
            bad = bad | ~jnp.isfinite(yc)
        sq = jnp.zeros(y[0].shape, dtype=jnp.float64)
        for yc, ync, ec in zip(y, y_new, y_err):
            y_cmp = jnp.where(bad, yc, ync)
            sq = sq + (ec / (atol + rtol * jnp.maximum(jnp.abs(yc), jnp.abs(y_cmp)))) ** 2
        return bad, jnp.sqrt(sq / len(y))

    def dense(self, y, kk, h, w, cols):
        return jnp.stack(
            [y[c][:, None] + h[:, None] * self.combine(w, kk[c][:, :, None]) for c in cols],
            axis=-1,
        )


_LAYOUTS = {False: _Block(), True: _Components()}


# ----------------------------------------------------------------------------- one step


def _clip_to_edge(t, h, t_edge, t_cap):
    """The step size tried: the proposal ``h`` capped to the segment's edge and to the
    output block's last sample ``t_cap``; a step that reaches the edge ends on it.

    Returns ``(h_try, hit, h_safe)``: ``hit`` where the step ends on the edge, ``h_safe``
    ``h_try`` where positive and 1 elsewhere (the dense output's divisor).
    """
    room = t_edge - t
    h_try = jnp.minimum(jnp.minimum(h, room), t_cap - t)
    hit = h_try >= room
    h_try = jnp.where(hit, room, h_try)
    h_safe = jnp.where(h_try > 0, h_try, 1.0)
    return h_try, hit, h_safe


def _tsit5_step(lay, rhs, y, k1, h):
    """One Tsit5 step of size ``h`` from ``y`` with first stage ``k1``.

    U_i = y + h sum_{m<i} a_im k_m and k_i = f(U_i) for stages 2..7 in a loop (one copy of
    the vector field in the compiled program); the new state y + h sum b_i k_i and the
    error estimate h sum e_i k_i. Returns ``(kk, y_new, y_err)``, ``kk`` the 7 stages.
    """
    kk = lay.each(lambda k: jnp.zeros((7,) + k.shape, dtype=k.dtype).at[0].set(k), k1)

    def stage(i, kk):
        a_i = jnp.asarray(A_PAD)[i]
        yi = lay.each(lambda yc, kc: yc + lay.lanewise(h) * lay.combine(a_i, kc), y, kk)
        return lay.each(lambda kc, fc: kc.at[i].set(fc), kk, rhs(yi))

    kk = jax.lax.fori_loop(1, 7, stage, kk)
    y_new = lay.each(lambda yc, kc: yc + lay.lanewise(h) * lay.combine(B_SOL, kc), y, kk)
    y_err = lay.each(lambda yc, kc: lay.lanewise(h) * lay.combine(B_ERR, kc), y, kk)
    return kk, y_new, y_err


def _error_ratio(lay, y, y_new, y_err, rtol, atol):
    """The RMS error ratio of a step per lane; infinite where the new state or the ratio
    is not finite."""
    bad, err = lay.error_norm(y, y_new, y_err, rtol, atol)
    return jnp.where(bad | ~jnp.isfinite(err), jnp.inf, err)


def _pi_step_size(err, h, h_try, prev_inv):
    """diffrax's PI step-size rule (``PIDController``, pcoeff 0.4, icoeff 0.3).

    factor = SAFETY (1/err)^((0.4 + 0.3)/5) (1/err_prev)^(-0.4/5), clipped to [1, 10]
    after an accepted step and to [0.2, 0.9] after a rejected one, not differentiated.
    Returns ``(accept, h_next, inv_store)``: ``inv_store`` the 1/err kept for the next
    step (1 where the error was zero or infinite).
    """
    accept = (err < 1.0) | (h_try <= 0.0)
    inv = jax.lax.stop_gradient(1.0 / jnp.maximum(err, 1e-300))
    inv = jnp.where(jnp.isinf(err), 0.0, inv)
    c1 = (0.4 + 0.3) / ERROR_ORDER
    c2 = -0.4 / ERROR_ORDER
    factor = SAFETY * inv**c1 * prev_inv**c2
    factor = jnp.clip(
        factor,
        jnp.where(accept, 1.0, FACTOR_MIN),
        jnp.where(accept, FACTOR_MAX, SAFETY),
    )
    factor = jax.lax.stop_gradient(factor)
    # An accepted step that was clipped (to an edge or to the output block, or of zero
    # length) keeps the controller's own proposal for the next step (after an accepted
    # step the factor is >= 1, so the proposal would not shrink anyway).
    h_next = jax.lax.stop_gradient(jnp.where(accept & (h_try < h), h, h_try * factor))
    inv_store = jnp.where((inv == 0) | jnp.isinf(inv), 1.0, inv)
    return accept, h_next, inv_store


def _scatter_samples(lay, grid, buf, jout, take, t, t_new, y, kk, h_try, h_safe):
    """Write the dense output at the samples in (t, t_new] into the buffer.

    A block of ``grid.block`` samples from ``jout`` per lane; theta = (t_j - t) / h and
    y(t_j) = y + h sum_i b_i(theta) k_i (Tsitouras' dense output). Rows of lanes that did
    not take a step point past the buffer (dropped); they stay distinct, so the scatter is
    declared unique (its JVP is then a plain scatter). Returns ``(buf, count)``, ``count``
    the samples covered per lane.
    """
    j = jout[:, None] + grid.offs[None, :]  # (B, block)
    tj = grid.t_start[:, None] + j.astype(jnp.float64) * grid.dt
    theta = (tj - t[:, None]) / h_safe[:, None]
    w = dense_weights(theta)  # (7, B, block)
    vals = lay.dense(y, kk, h_try, w, grid.cols)  # (B, block, len(cols))
    row = jnp.where(take[:, None], j, grid.n_samples + grid.block + grid.offs[None, :])
    buf = buf.at[grid.lanes[:, None], row].set(vals, mode="drop", unique_indices=True)
    count = jnp.sum((tj <= t_new[:, None]) & (j < grid.n_samples), axis=1).astype(jnp.int32)
    return buf, count


# ----------------------------------------------------------------------------- the loop


class _Grid:
    """The static and per-lane constants of one solve: lanes, start times, output grid
    (``dt``, ``n_samples``, ``block``, sampled columns ``cols``), segments and edges."""

    def __init__(self, edges, dt, n_samples, block, save, ny):
        nb = edges.shape[0]
        self.n_seg = edges.shape[1] - 1
        self.lanes = jnp.arange(nb)
        self.t_start = edges[:, 0]
        self.offs = jnp.arange(block)
        self.edges, self.dt, self.n_samples, self.block = edges, dt, n_samples, block
        self.cols = np.arange(ny) if save is None else np.asarray(save, dtype=int)

    def seg_arg(self, seg_args, seg):
        """Each lane's argument of the field in its segment ``seg`` (clipped to the last)."""
        s = jnp.clip(seg, 0, self.n_seg - 1)
        return jax.tree_util.tree_map(lambda a: a[self.lanes, s], seg_args)

    def next_edge(self, seg):
        """Each lane's end of its segment ``seg``."""
        return self.edges[self.lanes, jnp.clip(seg + 1, 0, self.n_seg)]

    def sample_cap(self, jout):
        """The time of the last sample one step may cover, from the next sample ``jout``."""
        return self.t_start + (jout + self.block - 1).astype(jnp.float64) * self.dt


def _initial_state(lay, grid, rhs, y0, dt0):
    """The loop's carry at the start: sample 0 is the initial state, stage 1 evaluated."""
    nb = y0.shape[0]
    buf = jnp.zeros((nb, grid.n_samples + grid.block, grid.cols.size), dtype=jnp.float64)
    buf = buf.at[:, 0, :].set(y0[:, grid.cols])
    y = lay.unstack(y0)
    seg0 = jnp.zeros(nb, dtype=jnp.int32)
    f0 = rhs(y, seg0)
    return dict(
        t=grid.t_start,
        y=y,
        f=f0,
        fsal=jnp.ones(nb, dtype=bool),
        h=jnp.full(nb, dt0, dtype=jnp.float64),
        seg=seg0,
        jout=jnp.ones(nb, dtype=jnp.int32),
        prev_inv=jnp.ones(nb, dtype=jnp.float64),
        steps=jnp.zeros(nb, dtype=jnp.int32),
        done=jnp.zeros(nb, dtype=bool),
        buf=buf,
    )


def _first_stage(lay, rhs, s, active):
    """Stage 1: first same as last, except after an edge (new commands) where it is
    recomputed (only when some active lane needs it)."""
    fsal = s["fsal"]
    return jax.lax.cond(
        jnp.any(~fsal & active),
        lambda: lay.each(lambda f, r: jnp.where(lay.lanewise(fsal), f, r), s["f"],
                         rhs(s["y"], s["seg"])),
        lambda: s["f"],
    )


def _step(lay, grid, rhs, rtol, atol, max_steps, s):
    """One step of every active lane: try, accept or reject, sample, advance."""
    t, y, h, seg = s["t"], s["y"], s["h"], s["seg"]
    active = ~s["done"]
    k1 = _first_stage(lay, rhs, s, active)
    t_edge = grid.next_edge(seg)
    h_try, hit, h_safe = _clip_to_edge(t, h, t_edge, grid.sample_cap(s["jout"]))
    kk, y_new, y_err = _tsit5_step(lay, lambda yi: rhs(yi, seg), y, k1, h_try)
    err = _error_ratio(lay, y, y_new, y_err, rtol, atol)
    accept, h_next, inv_store = _pi_step_size(err, h, h_try, s["prev_inv"])
    take = active & accept
    t_new = jnp.where(hit, t_edge, t + h_try)
    buf, count = _scatter_samples(lay, grid, s["buf"], s["jout"], take, t, t_new, y, kk,
                                  h_try, h_safe)
    seg_new = jnp.where(take & hit, seg + 1, seg)
    done_new = s["done"] | (take & hit & (seg_new >= grid.n_seg))
    steps = s["steps"] + active.astype(jnp.int32)
    done_new = done_new | (steps >= max_steps)
    return dict(
        t=jnp.where(take, t_new, t),
        y=lay.each(lambda yc, ync: jnp.where(lay.lanewise(take), ync, yc), y, y_new),
        f=lay.each(lambda kc, fc: jnp.where(lay.lanewise(take), kc[6], fc), kk, s["f"]),
        fsal=jnp.where(take, ~hit, s["fsal"]),
        h=jnp.where(active, h_next, h),
        seg=seg_new,
        jout=jnp.where(take, s["jout"] + count, s["jout"]),
        prev_inv=jnp.where(take, inv_store, s["prev_inv"]),
        steps=steps,
        done=done_new,
        buf=buf,
    )


def _solve(field, components, y0, edges, lane_args, seg_args, rtol, atol, dt, dt0, *,
           n_samples, max_steps, block, save):
    """``solve_segments`` in one of the two layouts: the state as one ``(n, B)`` block
    (``components`` False, ``field`` on vectors, :class:`_Block`) or as n arrays ``(B,)``
    (``field`` on tuples, :class:`_Components`)."""
    lay = _LAYOUTS[components]
    grid = _Grid(edges, dt, n_samples, block, save, y0.shape[1])
    batched_field = lay.batch_field(field)

    def rhs(y, seg):
        return lay.call(batched_field, y, lane_args, grid.seg_arg(seg_args, seg))

    state = _initial_state(lay, grid, rhs, y0, dt0)
    out = jax.lax.while_loop(
        lambda s: jnp.any(~s["done"]),
        lambda s: _step(lay, grid, rhs, rtol, atol, max_steps, s),
        state,
    )
    finished = out["seg"] >= grid.n_seg
    result = jnp.where(finished, RESULT_OK, RESULT_MAX_STEPS).astype(jnp.int32)
    return out["buf"][:, :n_samples, :], lay.stack(out["y"]).T, result, out["steps"]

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
    sensitivity_error_control: bool = True,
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
      out). For one lane (B = 1) the forward-mode derivative then integrates in the
      component layout (:class:`_Components`, up to ``MAX_COMPONENT_TANGENTS`` tangents).
    - `sensitivity_error_control`: forward mode (``jax.jvp``/``jax.jacfwd``) integrates the
      state and its tangents together with one step sequence; with this on (the default)
      the step's error ratio covers the tangents as well as the state (CVODES's full error
      control, ``errconS``; :func:`_sensitivity_error_ratio`), off the state's only (the
      tangent is then the exact JVP of the value solve's step sequence).

    **Returns:** ``(ys, y_end, result, num_steps)``: ``ys`` (B, n_samples, n),
    ``y_end`` (B, n), ``result`` (B,) int (0 ok, 1 step budget exhausted), ``num_steps``
    (B,) int. The values are those of the solve without tangents, in every case; with
    error control the tangents come from the (finer) step sequence of the augmented solve.
    """
    y0 = jnp.asarray(y0, dtype=jnp.float64)
    edges = jnp.asarray(edges, dtype=jnp.float64)
    # Everything traced is an argument (a custom_jvp must not close over tracers).
    config = dict(n_samples=n_samples, max_steps=max_steps, block=block, save=save)
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    args = (y0, edges, lane_args, seg_args, f64(rtol), f64(atol), f64(dt), f64(dt0))
    terms = field_terms if y0.shape[0] == 1 else None
    return _differentiable_solve(field, terms, bool(sensitivity_error_control), args, config)


#: Argument leaves never differentiated: rtol, atol and dt0 (the last leaves but dt).
_FIXED_FROM_END = (4, 3, 1)


def _differentiable_solve(field, field_terms, control, args, config):
    """``_solve(field, False, *args)`` with a ``custom_jvp`` (symbolic zeros) whose tangents
    are :func:`_solve_tangents`, in the layout :func:`_tangent_rule` picks.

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
        fixed = {len(leaves) - k for k in _FIXED_FROM_END}
        live = [
            k for k, tl in enumerate(t_leaves)
            if k not in fixed and not isinstance(tl, SymbolicZero)
            and tl.dtype != jax.dtypes.float0
        ]
        dead = [k for k in range(len(leaves)) if k not in live]
        primal_out = _solve(field, False, *primals, **config)
        zeros_int = [np.zeros(np.shape(o), dtype=jax.dtypes.float0) for o in primal_out[2:]]
        if not live:
            return primal_out, (jnp.zeros_like(primal_out[0]), jnp.zeros_like(primal_out[1]),
                                *zeros_int)

        def build(xs, others):
            full = [None] * len(leaves)
            for k, x in zip(live, xs):
                full[k] = x
            for k, x in zip(dead, others):
                full[k] = x
            return jax.tree_util.tree_unflatten(tree, full)

        p = [leaves[k] for k in live]
        pt = [t_leaves[k] for k in live]
        rule = _tangent_rule(field, field_terms, control, build, config)
        ys_d, yend_d = rule(p, pt, [leaves[k] for k in dead], _tangent_scale(p, pt))
        return primal_out, (ys_d, yend_d, *zeros_int)

    solve.defjvp(solve_jvp, symbolic_zeros=True)
    return solve(*args)


def _tangent_scale(p, pt):
    """The tangent's size relative to what it perturbs, rho = max over the differentiated
    leaves of max|v| / max|x| (max|x| taken as 1 where zero; rho 1 for a zero tangent).

    The tangent's absolute tolerance is ``atol rho``: CVODES's ``atol / |pbar|`` for the
    sensitivity to a parameter p_i (tangent e_i, pbar_i = p_i), here for any direction.
    """
    ratios = []
    for x, v in zip(p, pt):
        size = jnp.max(jnp.abs(x)) if jnp.size(x) else jnp.ones(())
        ratios.append(jnp.max(jnp.abs(v)) / jnp.where(size > 0, size, 1.0))
    rho = jnp.max(jnp.stack([jnp.asarray(r, jnp.float64) for r in ratios]))
    return jax.lax.stop_gradient(jnp.where(rho > 0, rho, 1.0))


def _tangent_rule(field, field_terms, control, build, config):
    """The tangents of the solve along one direction, and along k at once under ``vmap``
    of the tangents (``jax.jacfwd``): a ``custom_vmap`` whose rule integrates all k with
    the state in ONE loop (one step sequence; with error control, the worst tangent
    decides). The component layout for one lane with ``field_terms`` and up to
    ``MAX_COMPONENT_TANGENTS`` tangents, the block layout beyond; when the primals are
    batched too (``vmap`` over runs) each run is its own solve. Everything traced is an
    argument (a ``custom_vmap`` function must not close over tracers).
    """

    def run(components, p, pt, others, rho):
        fn = field_terms if components else field
        if not control:
            return _jvp_tangents(fn, components, build, p, pt, others, **config)
        return _solve_tangents(fn, components, build, p, pt, others, rho, **config)

    one = field_terms is not None

    def single(p, pt, others, rho):
        ys_d, yend_d = run(one, p, [t[None] for t in pt], others, rho[None])
        return ys_d[0], yend_d[0]

    @jax.custom_batching.custom_vmap
    def tangent_out(p, pt, others, rho):
        return single(p, pt, others, rho)

    @tangent_out.def_vmap
    def tangent_out_batched(axis_size, in_batched, p, pt, others, rho):
        p_b, t_b, o_b, r_b = in_batched
        if any(jax.tree_util.tree_leaves((p_b, o_b))):
            axes = lambda flags: [0 if b else None for b in flags]  # noqa: E731
            out = jax.vmap(single, in_axes=(axes(p_b), axes(t_b), axes(o_b),
                                            0 if r_b else None))(p, pt, others, rho)
        else:
            grow = lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)  # noqa: E731
            pt = [grow(t, b) for t, b in zip(pt, t_b)]
            rho = grow(rho, r_b)
            out = run(one and axis_size <= MAX_COMPONENT_TANGENTS, p, pt, others, rho)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return tangent_out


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


def _sensitivity_error_ratio(lay, yd, y_new_d, y_err_d, rtol, atol_s):
    """The error ratio of the tangents (CVODES ``errconS``): the RMS ratio of each
    tangent's own error estimate, scaled by ``atol_s[i] + rtol max(|s_i|, |s_i,new|)``,
    the largest over the k tangents (leading axis of ``yd``); ``(B,)``."""
    each = jax.vmap(lambda s, sn, se, a: _error_ratio(lay, s, sn, se, rtol, a))(
        yd, y_new_d, y_err_d, atol_s
    )
    return jnp.max(each, axis=0)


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


class _Problem:
    """One solve's inputs seen by a step: the layout, the grid and the batched field.

    ``args`` are ``solve_segments``' traced arguments ``(y0, edges, lane_args, seg_args,
    rtol, atol, dt, dt0)``; a step rebuilds this from them, so that forward-mode tangents
    of the edges, the lane and segment arguments and ``dt`` flow through it.
    """

    def __init__(self, field, components, args, n_samples, block, save):
        y0, edges, lane_args, seg_args, self.rtol, self.atol, dt, self.dt0 = args
        self.lay = _LAYOUTS[components]
        self.grid = _Grid(edges, dt, n_samples, block, save, y0.shape[1])
        self.y0 = y0
        batched_field = self.lay.batch_field(field)
        self.rhs = lambda y, seg: self.lay.call(
            batched_field, y, lane_args, self.grid.seg_arg(seg_args, seg)
        )


def _initial_state(pb):
    """The loop's carry at the start, as ``((t, y, f, buf), meta)``: the differentiable
    part (time, state, first stage, output buffer with sample 0 the initial state) and the
    controller's bookkeeping."""
    lay, grid = pb.lay, pb.grid
    nb = pb.y0.shape[0]
    buf = jnp.zeros((nb, grid.n_samples + grid.block, grid.cols.size), dtype=jnp.float64)
    buf = buf.at[:, 0, :].set(pb.y0[:, grid.cols])
    y = lay.unstack(pb.y0)
    seg0 = jnp.zeros(nb, dtype=jnp.int32)
    meta = dict(
        fsal=jnp.ones(nb, dtype=bool),
        h=jnp.full(nb, pb.dt0, dtype=jnp.float64),
        seg=seg0,
        jout=jnp.ones(nb, dtype=jnp.int32),
        prev_inv=jnp.ones(nb, dtype=jnp.float64),
        steps=jnp.zeros(nb, dtype=jnp.int32),
        done=jnp.zeros(nb, dtype=bool),
    )
    return (grid.t_start, y, pb.rhs(y, seg0), buf), meta


def _first_stage(lay, rhs, y, f, meta, active):
    """Stage 1: first same as last, except after an edge (new commands) where it is
    recomputed (only when some active lane needs it)."""
    fsal = meta["fsal"]
    return jax.lax.cond(
        jnp.any(~fsal & active),
        lambda: lay.each(lambda fc, r: jnp.where(lay.lanewise(fsal), fc, r), f,
                         rhs(y, meta["seg"])),
        lambda: f,
    )


def _try_step(pb, x, meta):
    """The trial step of every lane from the carry ``x = (t, y, f, buf)``.

    Returns ``((h_try, h_safe, t_edge, kk, y_new, y_err), hit)``: the floating-point part
    (differentiable) and where the step ends on its segment's edge.
    """
    t, y, f, _ = x
    k1 = _first_stage(pb.lay, pb.rhs, y, f, meta, ~meta["done"])
    t_edge = pb.grid.next_edge(meta["seg"])
    h_try, hit, h_safe = _clip_to_edge(t, meta["h"], t_edge, pb.grid.sample_cap(meta["jout"]))
    kk, y_new, y_err = _tsit5_step(pb.lay, lambda yi: pb.rhs(yi, meta["seg"]), y, k1, h_try)
    return (h_try, h_safe, t_edge, kk, y_new, y_err), hit


def _take_step(pb, x, trial, meta, take, hit):
    """The carry after the trial step where ``take`` (accepted, active), unchanged
    elsewhere, with the samples it covers written. Returns ``(x_new, count)``."""
    lay = pb.lay
    t, y, f, buf = x
    h_try, h_safe, t_edge, kk, y_new, _ = trial
    t_new = jnp.where(hit, t_edge, t + h_try)
    buf, count = _scatter_samples(lay, pb.grid, buf, meta["jout"], take, t, t_new, y, kk,
                                  h_try, h_safe)
    keep = lay.lanewise(take)
    x_new = (
        jnp.where(take, t_new, t),
        lay.each(lambda yc, ync: jnp.where(keep, ync, yc), y, y_new),
        lay.each(lambda kc, fc: jnp.where(keep, kc[6], fc), kk, f),
        buf,
    )
    return x_new, count


def _advance_meta(meta, n_seg, max_steps, take, hit, count, h_next, inv_store):
    """The controller's bookkeeping after a step (segment, samples, budget, done)."""
    active = ~meta["done"]
    seg_new = jnp.where(take & hit, meta["seg"] + 1, meta["seg"])
    steps = meta["steps"] + active.astype(jnp.int32)
    done = meta["done"] | (take & hit & (seg_new >= n_seg)) | (steps >= max_steps)
    return dict(
        fsal=jnp.where(take, ~hit, meta["fsal"]),
        h=jnp.where(active, h_next, meta["h"]),
        seg=seg_new,
        jout=jnp.where(take, meta["jout"] + count, meta["jout"]),
        prev_inv=jnp.where(take, inv_store, meta["prev_inv"]),
        steps=steps,
        done=done,
    )


def _outputs(pb, x, meta, n_samples):
    """``(ys, y_end, result, num_steps)`` from the final carry."""
    finished = meta["seg"] >= pb.grid.n_seg
    result = jnp.where(finished, RESULT_OK, RESULT_MAX_STEPS).astype(jnp.int32)
    return x[3][:, :n_samples, :], pb.lay.stack(x[1]).T, result, meta["steps"]


def _solve(field, components, *args, n_samples, max_steps, block, save):
    """``solve_segments``' values in one of the two layouts: the state as one ``(n, B)``
    block (``components`` False, ``field`` on vectors, :class:`_Block`) or as n arrays
    ``(B,)`` (``field`` on tuples, :class:`_Components`)."""
    pb = _Problem(field, components, args, n_samples, block, save)

    def body(c):
        x, meta = c
        trial, hit = _try_step(pb, x, meta)
        err = _error_ratio(pb.lay, x[1], trial[4], trial[5], pb.rtol, pb.atol)
        accept, h_next, inv_store = _pi_step_size(err, meta["h"], trial[0], meta["prev_inv"])
        take = ~meta["done"] & accept
        x_new, count = _take_step(pb, x, trial, meta, take, hit)
        return x_new, _advance_meta(meta, pb.grid.n_seg, max_steps, take, hit, count,
                                    h_next, inv_store)

    x, meta = jax.lax.while_loop(lambda c: jnp.any(~c[1]["done"]), body, _initial_state(pb))
    return _outputs(pb, x, meta, n_samples)


# ------------------------------------------------------------- forward-mode derivative


def _jvp_k(fn, primals, tangents):
    """``fn(*primals) -> (out, aux)`` and its JVPs along k tangents at once (each leaf of
    ``tangents`` with a leading k axis; the primal computed once). Returns ``(out,
    out_dot (k, ...), aux)``."""
    return jax.vmap(lambda t: jax.jvp(fn, primals, t, has_aux=True), out_axes=(None, 0, None))(
        tangents
    )


def _jvp_tangents(field, components, build, p, pt, others, **config):
    """The tangents of ``solve_segments``' ``(ys, y_end)`` along k directions without error
    control: JAX's JVP of the value solve (:func:`_solve`: its step sequence, steps chosen
    by the state's error alone and not differentiated), vmapped over the k tangents.

    JAX differentiates the whole loop at once and carries only the tangents that can be
    nonzero; it runs 1.4x faster than the same tangents stepped by :func:`_solve_tangents`
    (one lane, four tangents: docs/RESULTS.md, "Speed of the level-one model")."""

    def solve(q):
        return _solve(field, components, *build(q, others), **config)[:2]

    return jax.vmap(lambda t: jax.jvp(solve, (p,), (t,))[1])(pt)


def _solve_tangents(field, components, build, p, pt, others, rho, *,
                    n_samples, max_steps, block, save):
    """The error-controlled tangents of ``solve_segments``' ``(ys, y_end)`` along k
    directions, the state and its k tangents integrated together with ONE step sequence
    per lane.

    ``build(p, others)`` gives the solve's arguments from the differentiated leaves ``p``
    (tangents ``pt``, leading axis k) and the others. A step is the JVP of the Tsit5 step
    (the tangent's stages are the JVPs of the stages, its error estimate the JVP of the
    state's), with the step size's own tangent where the step ends on a parameter-dependent
    edge. The error ratio is the larger of the state's and
    :func:`_sensitivity_error_ratio` (tangent i scaled by ``atol rho[i] + rtol |s_i|``,
    ``rho`` from :func:`_tangent_scale`), so steps shrink where the tangents are hard to
    follow (without error control the tangents are :func:`_jvp_tangents`). Returns
    ``(ys_dot, y_end_dot)``, each with the leading k axis.
    """
    static = dict(n_samples=n_samples, block=block, save=save)
    problem = lambda q: _Problem(field, components, build(q, others), **static)  # noqa: E731
    pb = problem(p)
    x, xd, meta = _jvp_k(lambda q: _initial_state(problem(q)), (p,), (pt,))

    def body(c):
        x, xd, meta = c
        trial, trial_d, hit = _jvp_k(lambda q, xx: _try_step(problem(q), xx, meta), (p, x),
                                     (pt, xd))
        err = jnp.maximum(
            _error_ratio(pb.lay, x[1], trial[4], trial[5], pb.rtol, pb.atol),
            _sensitivity_error_ratio(pb.lay, xd[1], trial_d[4], trial_d[5], pb.rtol,
                                     pb.atol * rho),
        )
        accept, h_next, inv_store = _pi_step_size(err, meta["h"], trial[0], meta["prev_inv"])
        take = ~meta["done"] & accept
        x_new, xd_new, count = _jvp_k(
            lambda q, xx, tr: _take_step(problem(q), xx, tr, meta, take, hit),
            (p, x, trial), (pt, xd, trial_d),
        )
        meta = _advance_meta(meta, pb.grid.n_seg, max_steps, take, hit, count, h_next,
                             inv_store)
        return x_new, xd_new, meta

    _, xd, _ = jax.lax.while_loop(lambda c: jnp.any(~c[2]["done"]), body, (x, xd, meta))
    ys_d = xd[3][:, :, :n_samples, :]
    y_end_d = jax.vmap(lambda y: pb.lay.stack(y).T)(xd[1])
    return ys_d, y_end_d

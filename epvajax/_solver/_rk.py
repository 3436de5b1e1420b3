"""A batched, segment-aware Tsit5 integrator for many operating points at once.

Why this exists beside diffrax: ``jax.vmap`` of ``diffrax.diffeqsolve`` runs a batched
``while_loop`` whose carry (state, solver and controller state, and the whole saved-output
buffer) is selected lane by lane at every step, with the batch axis first. For the
18-state level-one model that costs more than the vector field itself: on the 18-point
matrix, saving the 40 us grid was ~45 % of the time, and one vmapped vector-field call with
the batch first costs ~3.7x the same call with the batch last (measured, see
``benchmarks/level_one.py``). This module solves a batch of independent problems in one
``lax.while_loop`` with a scalar predicate: every lane keeps its own time, step size and
controller state, the state is held batch-last ``(18, B)``, and output samples are
scattered into the buffer in place (no per-step select of the buffer).

It is the same method as ``diffrax.Tsit5`` with ``diffrax.PIDController`` (the same Butcher
tableau, imported from diffrax, the same dense output and the same PI step rule with
``factor`` non-differentiable), and ``tests/test_batched.py`` checks it against diffrax. It is
forward-differentiable (``jax.jvp``/``jax.jacfwd``; ``lax.while_loop`` has no reverse rule:
reverse mode goes through diffrax and ``epvajax._adjoint``). For one lane and up to
``MAX_COMPONENT_TANGENTS`` tangents the derivative is integrated with the state held
component by component (``solve_segments(..., field_terms=...)``; why: XLA:CPU's 512-byte
limit for sequential kernel execution, see ``solve_segments`` and docs/MODEL.md).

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
    _A,
    _A_PAD,
    _B_ERR,
    _B_SOL,
    ERROR_ORDER,
    FACTOR_MAX,
    FACTOR_MIN,
    RESULT_MAX_STEPS,
    RESULT_OK,
    SAFETY,
    _dense_weights,
)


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
    - `block`: most samples one step may cover (the step is capped to keep it).
    - `save`: optional tuple of state indices to sample (default all); ``ys`` then has
      ``len(save)`` columns in that order (less memory traffic when few are needed).
    - `field_terms`: optional, the same field term by term (a tuple of n scalars in and
      out). For one lane (B = 1) the forward-mode derivative (``jax.jvp``/``jax.jacfwd``)
      then integrates in the layout below; the values are the plain solve's.

    **Layout of the derivative.** The plain solve holds the state as one ``(n, B)`` block.
    With ``field_terms`` and one lane, the JVP rule holds the state, the stages and their
    tangents as one array per state component (``(B,)``, stages ``(7, B)``). On XLA:CPU a
    loop body whose every buffer is at most 512 bytes runs its kernels one after the other
    in the calling thread; one larger buffer anywhere in the body switches the whole body to
    the asynchronous executor, whose bookkeeping costs tens of nanoseconds per kernel. The
    vector field is a few hundred tiny kernels, so this decides its cost: measured on the
    level-one field with 4 forward-mode tangents (one lane), 20 us per evaluation with the
    state as one array against 7 us with a tuple of components; with up to 9 tangents
    the per-component stages of one lane stay under the 512 bytes (beyond, the block
    layout is used again). Without tangents the block layout is the faster one (its field
    output is one fused kernel), so the values always come from it, bit for bit; the
    tangents are those of the component solve, whose trajectory rounds differently (its
    derivatives differ from the block layout's at the solver's tolerance).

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

        # The values from the block solve (as without derivatives; under jax.jacfwd they
        # are unused and XLA drops that solve), the tangents from _tangents. Values apart
        # also keep jax.linearize working: the custom_vmap call has no partial-evaluation
        # rule, so it must produce no value that linearize needs to know.
        primal_out = _solve(field, False, *primals, **config)
        t_out = _tangents(of_live, [leaves[k] for k in live], [t_leaves[k] for k in live],
                          [leaves[k] for k in dead])
        return primal_out, t_out

    solve.defjvp(solve_jvp, symbolic_zeros=True)
    return solve(*args)


#: Most tangents integrated in the component layout: the tangents of one lane's stages of
#: one component, n x 7 doubles, stay within XLA:CPU's 512-byte sequential limit up to
#: n = 9. Beyond, the block layout is faster (the benchmark loss's Jacobian at 16 tangents:
#: 151 ms against 207 ms).
MAX_COMPONENT_TANGENTS = 9


def _tangents(fn, primals, tangents, others):
    """The tangent outputs of ``jax.jvp(lambda p: fn(layout, p, others), (primals,),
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


def _solve(field, components, y0, edges, lane_args, seg_args, rtol, atol, dt, dt0, *,
           n_samples, max_steps, block, save):
    """``solve_segments`` in one of the two layouts: the state as one ``(n, B)`` block
    (``components`` False, ``field`` on vectors) or as n arrays ``(B,)`` (``field`` on
    tuples). The arithmetic of the block layout is that of the earlier solver, op for op."""
    nb, ny = y0.shape
    n_seg = edges.shape[1] - 1
    lanes = jnp.arange(nb)
    t_start = edges[:, 0]
    offs = jnp.arange(block)

    if components:
        batched_field = jax.vmap(field, in_axes=(0, 0, 0), out_axes=0)

        def rhs(y, seg):
            return tuple(batched_field(tuple(y), lane_args, seg_arg_of(seg)))

        def split(y):  # (B, n) -> n arrays (B,)
            return tuple(y[:, c] for c in range(ny))

        def joined(y):  # -> (n, B)
            return jnp.stack(y)

        def lanewise(m, x):  # a (B,) mask or factor against one component
            return m

        def comb(w, kk):  # sum_j w[j] kk[j], unrolled (fusible), kk (7, B[, ...])
            acc = w[0] * kk[0]
            for j in range(1, 7):
                acc = acc + w[j] * kk[j]
            return acc

        def each(fn, *xs):
            return tuple(fn(*x) for x in zip(*xs))

    else:
        batched_field = jax.vmap(field, in_axes=(1, 0, 0), out_axes=1)

        def rhs(y, seg):
            return batched_field(y, lane_args, seg_arg_of(seg))

        def split(y):
            return y.T

        def joined(y):
            return y

        def lanewise(m, x):
            return m[None, :]

        def comb(w, kk):
            return jnp.tensordot(w, kk, axes=1)

        def each(fn, *xs):
            return fn(*xs)

    def seg_arg_of(seg):
        s = jnp.clip(seg, 0, n_seg - 1)
        return jax.tree_util.tree_map(lambda a: a[lanes, s], seg_args)

    # The output buffer: (B, n_samples + block, n); sample 0 is the initial state.
    cols = np.arange(ny) if save is None else np.asarray(save, dtype=int)
    buf = jnp.zeros((nb, n_samples + block, cols.size), dtype=jnp.float64)
    buf = buf.at[:, 0, :].set(y0[:, cols])
    yT = split(y0)
    seg0 = jnp.zeros(nb, dtype=jnp.int32)
    f0 = rhs(yT, seg0)
    state = dict(
        t=t_start,
        y=yT,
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

    def cond(s):
        return jnp.any(~s["done"])

    def body(s):
        t, y, h, seg = s["t"], s["y"], s["h"], s["seg"]
        active = ~s["done"]
        fsal = s["fsal"]
        # Stage 1: FSAL, except after an edge (new commands) where it is recomputed.
        k1 = jax.lax.cond(
            jnp.any(~fsal & active),
            lambda: each(lambda f, r: jnp.where(lanewise(fsal, f), f, r), s["f"], rhs(y, seg)),
            lambda: s["f"],
        )
        t_edge = edges[lanes, jnp.clip(seg + 1, 0, n_seg)]
        # Cap the step so that it covers at most `block` output samples.
        t_cap = t_start + (s["jout"] + block - 1).astype(jnp.float64) * dt
        room = t_edge - t
        h_try = jnp.minimum(jnp.minimum(h, room), t_cap - t)
        hit = h_try >= room
        h_try = jnp.where(hit, room, h_try)
        h_safe = jnp.where(h_try > 0, h_try, 1.0)

        # Stages 2..7 in a loop (one copy of the vector field in the compiled program).
        kk = each(lambda k: jnp.zeros((7,) + k.shape, dtype=k.dtype).at[0].set(k), k1)

        def stage(i, kk):
            a_i = jnp.asarray(_A_PAD)[i]
            yi = each(lambda yc, kc: yc + lanewise(h_try, yc) * comb(a_i, kc), y, kk)
            return each(lambda kc, fc: kc.at[i].set(fc), kk, rhs(yi, seg))

        kk = jax.lax.fori_loop(1, 7, stage, kk)
        y_new = each(lambda yc, kc: yc + lanewise(h_try, yc) * comb(_B_SOL, kc), y, kk)
        y_err = each(lambda yc, kc: lanewise(h_try, yc) * comb(_B_ERR, kc), y, kk)

        if components:
            bad = jnp.zeros(nb, dtype=bool)
            for yc in y_new:
                bad = bad | ~jnp.isfinite(yc)
            sq = jnp.zeros(nb, dtype=jnp.float64)
            for yc, ync, ec in zip(y, y_new, y_err):
                y_cmp = jnp.where(bad, yc, ync)
                sq = sq + (ec / (atol + rtol * jnp.maximum(jnp.abs(yc), jnp.abs(y_cmp)))) ** 2
            err = jnp.sqrt(sq / ny)
        else:
            bad = jnp.any(~jnp.isfinite(y_new), axis=0)
            y_cmp = jnp.where(bad[None, :], y, y_new)
            scale = atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y_cmp))
            err = jnp.sqrt(jnp.mean((y_err / scale) ** 2, axis=0))
        err = jnp.where(bad | ~jnp.isfinite(err), jnp.inf, err)
        accept = (err < 1.0) | (h_try <= 0.0)
        inv = jax.lax.stop_gradient(1.0 / jnp.maximum(err, 1e-300))
        inv = jnp.where(jnp.isinf(err), 0.0, inv)
        c1 = (0.4 + 0.3) / ERROR_ORDER
        c2 = -0.4 / ERROR_ORDER
        factor = SAFETY * inv**c1 * s["prev_inv"] ** c2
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

        take = active & accept
        t_new = jnp.where(hit, t_edge, t + h_try)
        # Dense output for the samples in (t, t_new]: a block starting at jout.
        j = s["jout"][:, None] + offs[None, :]  # (B, block)
        tj = t_start[:, None] + j.astype(jnp.float64) * dt
        theta = (tj - t[:, None]) / h_safe[:, None]
        w = _dense_weights(theta)  # (7, B, block)
        if components:
            vals = jnp.stack(
                [y[c][:, None] + h_try[:, None] * comb(w, kk[c][:, :, None]) for c in cols],
                axis=-1,
            )  # (B, block, len(cols))
        else:
            vals = y[cols].T[:, None, :] + h_try[:, None, None] * jnp.einsum(
                "ibk,inb->bkn", w, kk[:, cols]
            )
        # Rows of lanes that did not take a step point past the buffer (dropped); they stay
        # distinct, so the scatter is declared unique (its JVP is then a plain scatter).
        row = jnp.where(take[:, None], j, n_samples + block + offs[None, :])
        buf = s["buf"].at[lanes[:, None], row].set(vals, mode="drop", unique_indices=True)
        count = jnp.sum((tj <= t_new[:, None]) & (j < n_samples), axis=1).astype(jnp.int32)

        seg_new = jnp.where(take & hit, seg + 1, seg)
        done_new = s["done"] | (take & hit & (seg_new >= n_seg))
        steps = s["steps"] + active.astype(jnp.int32)
        done_new = done_new | (steps >= max_steps)
        return dict(
            t=jnp.where(take, t_new, t),
            y=each(lambda yc, ync: jnp.where(lanewise(take, yc), ync, yc), y, y_new),
            f=each(lambda kc, fc: jnp.where(lanewise(take, fc), kc[6], fc), kk, s["f"]),
            fsal=jnp.where(take, ~hit, s["fsal"]),
            h=jnp.where(active, h_next, h),
            seg=seg_new,
            jout=jnp.where(take, s["jout"] + count, s["jout"]),
            prev_inv=jnp.where(take, inv_store, s["prev_inv"]),
            steps=steps,
            done=done_new,
            buf=buf,
        )

    out = jax.lax.while_loop(cond, body, state)
    finished = out["seg"] >= n_seg
    result = jnp.where(finished, RESULT_OK, RESULT_MAX_STEPS).astype(jnp.int32)
    return out["buf"][:, :n_samples, :], joined(out["y"]).T, result, out["steps"]

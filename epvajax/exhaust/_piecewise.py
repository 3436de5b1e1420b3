"""The controller's model: the opening stage (4.10) with the piecewise-linear back-pressure
force F_b(x) = p x + q of Sec. 4.3.1 (three segments, breaks at 2 mm and 8 mm, Fig 4.18).

In segment j the motion obeys $M\\ddot x + C_f\\dot x + (K_p + p_j) x = F - q_j - K_p\\delta_p$
with F the actuator force: ``f_air + f_oil`` while the pulse acts (ICP, Eq. 4.28:
$W = q + K_p\\delta_p - F_a$) and ``f_oil`` after it (PDC, Eq. 4.12: $Q = K_p\\delta_p + q$;
the oil on the cap stays, as in the level-two model, so Q here is $K_p\\delta_p + q - f_{oil}$).
An optional ``k_off`` replaces K_p in the stiffness after the pulse (the level-one
plant's identified model: its trapped air acts as a spring once the inlet shuts).

- :func:`pdc`: the peak after the pulse, followed exactly across the segment breaks: the
  peak of the current segment is taken if it lies inside the segment; otherwise the time
  the valve reaches the break (Newton from below on the concave, rising x(t), safeguarded
  to [0, t_peak]) and the state there start the next segment.
- :func:`icp`: the state after the solenoid-2 delay, followed across the breaks exactly as
  the PDC is (the thesis uses one segment over the whole delay).
- :func:`fit_segments`: continuous three-segment least-squares fit of (x, F_b) samples.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..units import MM
from ._linear import peak_displacement, predict_state

BREAKS = (2.0 * MM, 8.0 * MM)  # Sec. 4.3.1
_NEWTON = 8


class SegmentModel(eqx.Module):
    """Opening-stage linear model with the piecewise F_b (SI; all scalars but p, q (3,))."""

    mass: jnp.ndarray
    c_f: jnp.ndarray
    k_p: jnp.ndarray
    delta_p: jnp.ndarray
    f_air: jnp.ndarray
    f_oil: jnp.ndarray
    p: jnp.ndarray  # N/m, slopes p_1..p_3
    q: jnp.ndarray  # N, intercepts q_1..q_3
    breaks: jnp.ndarray  # m, (2,)
    # N/m: the stiffness after the pulse (PDC, pulse-off transitions) in place of k_p;
    # None (the default, and the level-two plant's model): k_p, as in Eq. 4.12
    k_off: jnp.ndarray | None = None

    def index(self, x):
        """Segment index 0, 1, 2 of lift x (x <= 2 mm, <= 8 mm, above)."""
        return (x > self.breaks[0]).astype(jnp.int32) + (x > self.breaks[1]).astype(jnp.int32)

    def by_index(self, j):
        """(K = K_p + p_j, q_j, upper break of segment j) for index j (array)."""
        p = jnp.where(j == 0, self.p[0], jnp.where(j == 1, self.p[1], self.p[2]))
        q = jnp.where(j == 0, self.q[0], jnp.where(j == 1, self.q[1], self.q[2]))
        up = jnp.where(j == 0, self.breaks[0], jnp.where(j == 1, self.breaks[1], jnp.inf))
        return self.k_p + p, q, up

    def by_index_off(self, j):
        """As :meth:`by_index` after the pulse: K = k_off + p_j (k_p + p_j without k_off)."""
        if self.k_off is None:
            return self.by_index(j)
        k, q, up = self.by_index(j)
        p = jnp.where(j == 0, self.p[0], jnp.where(j == 1, self.p[1], self.p[2]))
        return self.k_off + p, q, up

    def select(self, x):
        """(K, q) of the segment that contains x."""
        k, q, _ = self.by_index(self.index(x))
        return k, q

    def force_fit(self, x):
        """The fitted F_b(x) = p x + q, N."""
        k, q = self.select(x)
        return (k - self.k_p) * x + q


def icp(model: SegmentModel, x0, v0, horizon, n_sub: int | None = None):
    """Predicted (x, v) after ``horizon`` s with the pulse on: the ICP of Sec. 4.3.2.

    Follows the motion across the segment breaks exactly: in the segment of the current
    state, the closed form (4.28) over the remaining horizon; if that ends above the
    segment's upper break, the time the valve reaches the break (safeguarded Newton on the
    bracket [0, remaining horizon]) and the state there start the next segment. At most
    three stages (two breaks). ``n_sub`` (optional) splits the horizon into that many equal
    substeps each in the segment of its starting state, a coarser scheme (kept for
    comparison: at 3 m/s a 0.5 ms substep runs 1.5 mm past a break in the wrong segment).
    """
    if n_sub is not None:
        h = horizon / n_sub

        def body(_, xv):
            x, v = xv
            k, q = model.select(x)
            w = q + model.k_p * model.delta_p - model.f_air - model.f_oil
            return predict_state(model.mass, model.c_f, k, w, x, v, h)

        return jax.lax.fori_loop(0, n_sub, body, (x0, v0))

    x0, v0 = jnp.broadcast_arrays(jnp.asarray(x0, jnp.float64), jnp.asarray(v0, jnp.float64))
    horizon = jnp.broadcast_to(jnp.asarray(horizon, jnp.float64), x0.shape)

    def stage(_, c):
        x, v, left, seg = c
        k, q, upper = model.by_index(seg)
        w = q + model.k_p * model.delta_p - model.f_air - model.f_oil
        xe, ve = predict_state(model.mass, model.c_f, k, w, x, v, left)
        cross = (xe > upper) & (seg < 2) & (left > 0.0)
        ub = jnp.where(cross, upper, x)

        def newton(_, b):
            lo, hi, tb = b
            xb, vb = predict_state(model.mass, model.c_f, k, w, x, v, tb)
            above = xb > ub
            lo, hi = jnp.where(above, lo, tb), jnp.where(above, tb, hi)
            step = tb - (xb - ub) / jnp.where(vb > 0.0, vb, 1.0)
            ok = (vb > 0.0) & (step > lo) & (step < hi)
            return lo, hi, jnp.where(ok, step, 0.5 * (lo + hi))

        z = jnp.zeros_like(x)
        _, _, tb = jax.lax.cond(
            jnp.any(cross),
            lambda: jax.lax.fori_loop(0, _NEWTON, newton, (z, left, left)),
            lambda: (z, left, left),
        )
        xb, vb = predict_state(model.mass, model.c_f, k, w, x, v, tb)
        x = jnp.where(cross, ub, xe)
        v = jnp.where(cross, vb, ve)
        left = jnp.where(cross, left - tb, 0.0)
        return x, v, left, jnp.where(cross, seg + 1, seg)

    c0 = (x0, v0, horizon, model.index(x0))

    def maybe_stage(i, c):
        return jax.lax.cond(jnp.all(c[2] <= 0.0), lambda c: c, lambda c: stage(i, c), c)

    out = jax.lax.fori_loop(0, 3, maybe_stage, c0)
    return out[0], out[1]


def pdc(model: SegmentModel, x0, v0):
    """Predicted peak (x_peak, t_peak) after the pulse ends at state (x0, v0): Sec. 4.3.1."""

    def stage(_, c):
        x, v, t_acc, done, xp, tp, seg = c
        k, q, upper = model.by_index_off(seg)
        big_q = model.k_p * model.delta_p + q - model.f_oil
        xk, tk = peak_displacement(model.mass, model.c_f, k, big_q, x, v)
        inside = xk <= upper
        new = ~done & inside
        xp = jnp.where(new, xk, xp)
        tp = jnp.where(new, t_acc + tk, tp)
        # time to reach the break: x(t) rises on [0, tk]; Newton from t = 0
        t_hi = jnp.where(jnp.isfinite(tk), tk, 1.0)
        ub = jnp.where(jnp.isfinite(upper), upper, x + 1.0)

        def newton(_, tb):
            xb, vb = predict_state(model.mass, model.c_f, k, big_q, x, v, tb)
            step = (ub - xb) / jnp.where(vb > 0.0, vb, 1.0)
            return jnp.clip(tb + jnp.where(vb > 0.0, step, t_hi - tb), 0.0, t_hi)

        # skip the root find when no element crosses (a real branch for one valve in real
        # time; under vmap lax.cond becomes a select and both sides run)
        tb = jax.lax.cond(
            jnp.any(~done & ~inside),
            lambda: jax.lax.fori_loop(0, _NEWTON, newton, jnp.zeros_like(x)),
            lambda: jnp.zeros_like(x),
        )
        xb, vb = predict_state(model.mass, model.c_f, k, big_q, x, v, tb)
        reached = xb >= ub - 1e-9
        # a valve that never stops and never reaches the break (creeping to equilibrium)
        stuck = ~done & ~inside & ~reached
        xp = jnp.where(stuck, jnp.inf, xp)
        tp = jnp.where(stuck, jnp.inf, tp)
        done = done | inside | stuck
        x = jnp.where(done, x, ub)
        v = jnp.where(done, v, vb)
        t_acc = jnp.where(done, t_acc, t_acc + tb)
        return x, v, t_acc, done, xp, tp, jnp.minimum(seg + 1, 2)

    x0, v0 = jnp.broadcast_arrays(jnp.asarray(x0, jnp.float64), jnp.asarray(v0, jnp.float64))
    z = jnp.zeros_like(x0)
    c0 = (x0, v0, z, jnp.zeros(x0.shape, dtype=bool), x0, z, model.index(x0))

    def maybe_stage(i, c):
        return jax.lax.cond(jnp.all(c[3]), lambda c: c, lambda c: stage(i, c), c)

    out = jax.lax.fori_loop(0, 3, maybe_stage, c0)
    return out[4], out[5]


def fit_segments(x, f, weights=None, breaks=BREAKS):
    """Continuous three-segment least-squares fit F_b ~ p x + q (Fig 4.18).

    **Arguments:** `x` lifts (m), `f` forces (N), flat arrays; optional `weights`.

    **Returns:** `(p, q)`, arrays of shape (3,) in N/m and N.
    """
    x = jnp.ravel(jnp.asarray(x, dtype=jnp.float64))
    f = jnp.ravel(jnp.asarray(f, dtype=jnp.float64))
    wts = jnp.ones_like(x) if weights is None else jnp.ravel(jnp.asarray(weights))
    basis = _hinge_basis(x, breaks)
    sw = jnp.sqrt(wts)
    coef = jnp.linalg.lstsq(basis * sw[:, None], f * sw)[0]
    return _segment_pq(coef, breaks)


def _hinge_basis(x, breaks):
    """Columns 1, x, (x - b1)+, (x - b2)+: a continuous three-segment line in x."""
    b1, b2 = breaks
    return jnp.stack(
        [jnp.ones_like(x), x, jnp.maximum(x - b1, 0.0), jnp.maximum(x - b2, 0.0)], axis=1
    )


def _segment_pq(c, breaks):
    """Per-segment slopes p and intercepts q, shape (3,), of hinge coefficients ``c``."""
    b1, b2 = breaks
    c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
    p = jnp.stack([c1, c1 + c2, c1 + c2 + c3])
    q = jnp.stack([c0, c0 - c2 * b1, c0 - c2 * b1 - c3 * b2])
    return p, q


def fit_segments_pressure(x, f, d, weights=None, breaks=BREAKS):
    """Continuous three-segment fit whose coefficients are affine in the cycle's relative
    back pressure before opening, ``d = P_0 / P_mean - 1``:
    ``F_b ~ (p + d p') x + (q + d q')`` (Fig 4.18 per cycle).

    **Arguments:** `x` lifts (m), `f` forces (N), `d` the relative pressure of each sample's
    cycle (-), flat arrays of one length; optional `weights`.

    **Returns:** `(p, q, p', q')`, arrays of shape (3,). Proportional scaling with the
    pressure is the special case ``p' = p, q' = q`` (exact for choked blowdown at a fixed
    lift history; the lift history itself changes with the pressure).
    """
    x = jnp.ravel(jnp.asarray(x, dtype=jnp.float64))
    f = jnp.ravel(jnp.asarray(f, dtype=jnp.float64))
    d = jnp.ravel(jnp.asarray(d, dtype=jnp.float64))
    wts = jnp.ones_like(x) if weights is None else jnp.ravel(jnp.asarray(weights))
    base = _hinge_basis(x, breaks)
    basis = jnp.concatenate([base, base * d[:, None]], axis=1)
    sw = jnp.sqrt(wts)
    coef = jnp.linalg.lstsq(basis * sw[:, None], f * sw)[0]
    p, q = _segment_pq(coef[:4], breaks)
    p1, q1 = _segment_pq(coef[4:], breaks)
    return p, q, p1, q1


class Transitions(eqx.Module):
    """Exact one-sample transitions of the three segments' linear models (4.10), pulse on
    and off: ``[x, v]_{k+1} = phi_j [x, v]_k + gam_j`` over one period h (constant force
    in a segment, so exact there). Built from the closed form :func:`predict_state`
    (linear in x0, v0 and W)."""

    phi_on: jnp.ndarray  # (3, 2, 2)
    gam_on: jnp.ndarray  # (3, 2)
    phi_off: jnp.ndarray
    gam_off: jnp.ndarray
    h: jnp.ndarray


def transitions(model: SegmentModel, h) -> Transitions:
    """The per-segment transitions over h s (see :class:`Transitions`)."""

    def seg(j, pulse):
        k_stage = model.k_p if (pulse or model.k_off is None) else model.k_off
        k = k_stage + model.p[j]
        w = model.q[j] + model.k_p * model.delta_p - model.f_oil - pulse * model.f_air
        m, c = model.mass, model.c_f
        xa, va = predict_state(m, c, k, 0.0, 1.0, 0.0, h)
        xb, vb = predict_state(m, c, k, 0.0, 0.0, 1.0, h)
        xg, vg = predict_state(m, c, k, w, 0.0, 0.0, h)
        return jnp.stack([jnp.stack([xa, xb]), jnp.stack([va, vb])]), jnp.stack([xg, vg])

    on = [seg(j, 1.0) for j in range(3)]
    off = [seg(j, 0.0) for j in range(3)]
    return Transitions(
        phi_on=jnp.stack([a for a, _ in on]), gam_on=jnp.stack([b for _, b in on]),
        phi_off=jnp.stack([a for a, _ in off]), gam_off=jnp.stack([b for _, b in off]),
        h=jnp.asarray(h, jnp.float64),
    )  # fmt: skip


def _advance(phi, gam, model, x, v):
    j = model.index(x)
    p, g = phi[j], gam[j]
    x2 = p[..., 0, 0] * x + p[..., 0, 1] * v + g[..., 0]
    return x2, p[..., 1, 0] * x + p[..., 1, 1] * v + g[..., 1]


def icp_sampled(tr: Transitions, model: SegmentModel, x0, v0, n: int):
    """ICP over ``n`` samples (horizon n h) with the pulse on: exact per sample, each in
    the segment of its starting state (at 3 m/s the state runs at most 0.12 mm past a
    break for one 40 us sample: about 2 mm/s of velocity error)."""

    def body(_, xv):
        return _advance(tr.phi_on, tr.gam_on, model, *xv)

    xv = (jnp.asarray(x0, jnp.float64), jnp.asarray(v0, jnp.float64))
    return jax.lax.fori_loop(0, n, body, xv)


def pdc_sampled(tr: Transitions, model: SegmentModel, x0, v0, n_max: int):
    """PDC by exact per-sample transitions with the pulse off: the valve is stepped until
    its velocity changes sign (at most ``n_max`` samples; +inf if it has not stopped by
    then), the peak taken in that sample with the velocity linear over it. Returns x_peak.
    ``x_peak = x0`` when ``v0 <= 0``."""
    x0 = jnp.asarray(x0, jnp.float64)
    v0 = jnp.asarray(v0, jnp.float64)

    def body(c):
        i, x, v, done, xp = c
        x2, v2 = _advance(tr.phi_off, tr.gam_off, model, x, v)
        stop = ~done & (v2 <= 0.0)
        frac = v / jnp.where(v - v2 > 0.0, v - v2, 1.0)
        xp = jnp.where(stop, x + 0.5 * v * frac * tr.h, xp)
        return i + 1, x2, v2, done | stop, xp

    def more(c):  # stops when every element has peaked (a real exit for one valve)
        return (c[0] < n_max) & ~jnp.all(c[3])

    c0 = (jnp.asarray(0), x0, v0, v0 <= 0.0, x0)
    _, _, _, done, xp = jax.lax.while_loop(more, body, c0)
    return jnp.where(done, xp, jnp.inf)


def pdc_creep(tr: Transitions, model: SegmentModel, x0, v0, n_pdc: int):
    """:func:`pdc_sampled` for a damping-dominated model: a valve that has not stopped
    within ``n_pdc`` samples is taken to creep to where it is then (with the velocity still
    positive the lift is rising, so that is its highest point; in a segment of positive
    stiffness it is the equilibrium the overdamped valve tends to) instead of +inf ("never
    stops", which would fire solenoid 2 at once). The level-one exhaust model creeps: its
    identified damping and stiffness give c/K of ~15-40 ms
    (:func:`epvajax.exhaust.identify_level_one`)."""
    xp = pdc_sampled(tr, model, x0, v0, n_pdc)

    def creep():
        x0b, v0b = jnp.broadcast_arrays(jnp.asarray(x0, jnp.float64), jnp.asarray(v0, jnp.float64))
        body = lambda _, xv: _advance(tr.phi_off, tr.gam_off, model, *xv)  # noqa: E731
        return jax.lax.fori_loop(0, n_pdc, body, (x0b, v0b))[0]

    never = ~jnp.isfinite(xp)
    x_end = jax.lax.cond(jnp.any(never), creep, lambda: jnp.broadcast_to(xp, jnp.shape(xp)))
    return jnp.where(never, x_end, xp)

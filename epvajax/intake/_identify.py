"""Identification of C_f1, C_f2 on a recording, as the thesis does on bench data (Sec. 3.4.3).

Two methods on the same cycles:

- ``mit``: the online MIT rule of :mod:`._mit`, cycle by cycle under ``lax.scan``, with the
  windows and delays found by :mod:`._detect` (open-loop gains throughout);
- ``gradient``: an offline least-squares fit of C_f1 (opening windows) and C_f2 (closing
  windows) over all the cycles at once: Levenberg-Marquardt (optimistix) on forward-mode
  sensitivities of the same window models, the same detected windows.

The rest of the level-two model (air force, delays, damper) comes from the model reduction
of the recording's first cycle (:func:`epvajax.level_two.reduce_level_one`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._errors import EpvaError
from ..level_two import LevelTwoParams
from ._detect import detect_points, free_return_start, solenoid_delay, state_at_drop
from ._feedforward import delta1_exact, delta1_hat, return_time_exact
from ._loop import IntakeSettings
from ._mit import mit_window


class CycleData(eqx.Module):
    """Cycles of a recording on a common grid: (K, n) arrays and (K,) commands (SI)."""

    t: jnp.ndarray  # (n,) s from each cycle's start
    lift: jnp.ndarray  # (K, n) m
    i1: jnp.ndarray  # (K, n) A (zeros when not recorded)
    i2: jnp.ndarray
    t_on1: jnp.ndarray  # (K,)
    lag: jnp.ndarray
    t_off1: jnp.ndarray
    has_current: bool = eqx.field(static=True)


def _edge(cmd, up=True):
    d = np.diff(cmd.astype(float))
    idx = np.flatnonzero(d > 0.5) if up else np.flatnonzero(d < -0.5)
    return idx[0] + 1 if idx.size else None


def cycles_from_recording(rec) -> CycleData:
    """Split a bench :class:`~epvajax.bench.Recording` into cycles of equal length (the
    shortest cycle's; commands from the solenoid command edges). **Returns** the
    :class:`CycleData` (SI); raises :class:`~epvajax.EpvaError` with fewer than two cycles
    or a cycle without all three command edges."""
    sl = rec.cycle_slices()
    if len(sl) < 2:
        raise EpvaError(f"{rec.source}: at least two cycles are needed, found {len(sl)}")
    n = min(s.stop - s.start for s in sl)
    dt = rec.dt
    lifts, i1s, i2s, on1, lag, off1 = [], [], [], [], [], []
    for k, s in enumerate(sl):
        seg = slice(s.start, s.start + n)
        c1, c2 = rec.sol1_cmd[seg], rec.sol2_cmd[seg]
        k1 = 0 if c1[0] > 0.5 else _edge(c1, True)
        k2 = _edge(c2, True)
        kf = _edge(c1, False)
        if k1 is None or k2 is None or kf is None:
            raise EpvaError(f"{rec.source}: cycle {k}: solenoid commands lack an edge")
        on1.append(k1 * dt)
        lag.append((k2 - k1) * dt)
        off1.append(kf * dt)
        lifts.append(rec.lift[seg])
        z = np.zeros(n)
        i1s.append(z if rec.sol1_current is None else rec.sol1_current[seg])
        i2s.append(z if rec.sol2_current is None else rec.sol2_current[seg])
    f = lambda x: jnp.asarray(np.asarray(x, dtype=float))  # noqa: E731
    return CycleData(
        t=f(np.arange(n) * dt), lift=f(lifts), i1=f(i1s), i2=f(i2s), t_on1=f(on1),
        lag=f(lag), t_off1=f(off1),
        has_current=rec.sol1_current is not None and rec.sol2_current is not None,
    )


def _windows(model, settings, cd: CycleData, lift, i2, t_on1, lag, t_off1):
    """Detected windows of one cycle, as mit_window keyword sets (without c0, gamma)."""
    if cd.has_current:
        d2, _ = solenoid_delay(cd.t, i2, t_on1 + lag)
        d2 = d2 + settings.pulse_end_extra
    else:
        d2 = model.dt2
    pts = detect_points(cd.t, lift, t_off1, model.damper_p1)
    ow = dict(t0=pts.t_start, t_end=pts.t_peak, t_pulse_end=t_on1 + lag + d2,
              y0=jnp.float64(0.0), f_pulse=model.f_pulse, f_free=model.f_free,
              mass=model.mass, k_p=model.k_p)
    t_fr, y_fr = free_return_start(cd.t, lift, pts.t_return, pts.t_point4)
    tc0, yc0, vc0 = state_at_drop(cd.t, lift, y_fr, t_fr, settings.close_start_drop)
    late = settings.close_start_drop > 0
    tc0 = jnp.where(late, tc0, pts.t_return)
    cw = dict(t0=tc0, t_end=pts.t_point4, t_pulse_end=tc0,
              y0=jnp.where(late, yc0, pts.y_return), v0=jnp.where(late, vc0, 0.0),
              f_pulse=model.f_free, f_free=model.f_free, mass=model.mass, k_p=model.k_p)
    return ow, cw, pts, d2


@eqx.filter_jit
def identify_mit(model: LevelTwoParams, settings: IntakeSettings, cd: CycleData):
    """The MIT rule over every cycle; returns per-cycle arrays (c_f1, c_f2, errors, ...)."""
    dt = cd.t[1] - cd.t[0]

    def body(carry, xs):
        c1, c2 = carry
        lift, i2, on1, lag, off1 = xs
        ow, cw, pts, d2 = _windows(model, settings, cd, lift, i2, on1, lag, off1)
        ow = dict(ow, n_window=settings.n_open_window)
        cw = dict(cw, n_window=settings.n_close_window)
        def energy(c, w):
            p = mit_window(cd.t, lift, c0=c, gamma=0.0, adapt=False, **w).sensitivity
            return jnp.maximum(jnp.nansum(p**2) * dt, 1e-30)

        e1, e2 = energy(c1, ow), energy(c2, cw)
        w1 = mit_window(cd.t, lift, c0=c1, gamma=settings.gamma1_open / e1, **ow)
        w2 = mit_window(cd.t, lift, c0=c2, gamma=settings.gamma2_open / e2, **cw)
        n1 = jnp.clip(w1.c, settings.c_min, settings.c_max)
        n2 = jnp.clip(w2.c, settings.c_min, settings.c_max)
        m1 = eqx.tree_at(lambda q: q.c_f1, model, n1)
        d1o = delta1_hat(delta1_exact(m1, n1, pts.y_peak), pts.t_start - on1, d2)
        d2o = return_time_exact(model, n2, pts.y_return)
        rec = dict(c_f1=n1, c_f2=n2, rms_open=w1.rms_error, rms_close=w2.rms_error,
                   delta1o_measured=d1o, delta2o_measured=d2o, peak=pts.y_peak, lag=lag)
        return (n1, n2), rec

    x0 = (jnp.float64(settings.c1_init), jnp.float64(settings.c2_init))
    _, recs = jax.lax.scan(body, x0, (cd.lift, cd.i2, cd.t_on1, cd.lag, cd.t_off1))
    return recs


@eqx.filter_jit
def identify_gradient(
    model: LevelTwoParams, settings: IntakeSettings, cd: CycleData, n_cycles=None
):
    """Offline least squares of (C_f1, C_f2) over the first ``n_cycles`` cycles' windows.

    Returns ``(c_f1, c_f2, stderr1, stderr2, rms, steps)``; standard errors from the
    Gauss-Newton matrix with the residual variance.
    """
    k = cd.lift.shape[0] if n_cycles is None else n_cycles
    sl = lambda x: x[:k]  # noqa: E731
    wins = jax.vmap(lambda l_, i2, a, b, c: _windows(model, settings, cd, l_, i2, a, b, c)[:2])(
        sl(cd.lift), sl(cd.i2), sl(cd.t_on1), sl(cd.lag), sl(cd.t_off1))
    ow, cw = wins
    lifts = sl(cd.lift)

    def res(x, _):
        c1, c2 = jnp.exp(x[0]), jnp.exp(x[1])

        def one(lift, o, c):
            r1 = mit_window(cd.t, lift, c0=c1, gamma=0.0, adapt=False,
                            n_window=settings.n_open_window, **o).error
            r2 = mit_window(cd.t, lift, c0=c2, gamma=0.0, adapt=False,
                            n_window=settings.n_close_window, **c).error
            return jnp.concatenate([r1, r2])

        r = jax.vmap(one)(lifts, ow, cw)
        return jnp.where(jnp.isfinite(r), r, 0.0).ravel() / 1e-3

    x0 = jnp.log(jnp.array([settings.c1_init, settings.c2_init]))
    sol = optx.least_squares(res, optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10), x0,
                             max_steps=100, throw=False, options=dict(jac="fwd"))
    x = sol.value
    r = res(x, None)
    jac = jax.jacfwd(lambda z: res(z, None))(x)
    m = jnp.sum(r != 0.0)
    s2 = jnp.sum(r * r) / jnp.maximum(m - 2, 1)
    cov = jnp.linalg.inv(jac.T @ jac) * s2
    c = jnp.exp(x)
    se = c * jnp.sqrt(jnp.diag(cov))  # delta method through the log
    rms = jnp.sqrt(jnp.sum(r * r) / jnp.maximum(m, 1)) * 1e-3
    return c[0], c[1], se[0], se[1], rms, sol.stats["num_steps"]

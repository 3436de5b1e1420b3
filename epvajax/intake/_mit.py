"""The MIT rule of Sec. 3.3.2: model-reference identification of C_f1 and C_f2.

Opening stage (Eqs. 3.9-3.17): the model ``M y_m'' + C_m y_m' + K_p (y_m + delta_p) = u(t)``
runs beside the plant from the detected start point, with the pulse force ``u`` built from
the solenoid timing (it "starts at the same point as the plant output"). With
``e = y - y_m`` the gradient ``p = de/dC_m`` obeys, from (3.16),

$$\\dot p = \\frac{1}{M}\\Big(z_m - C_m p - K_p \\int p\\,dt\\Big),\\qquad
\\dot C_m = -\\gamma\\, p\\, e \\quad (3.17)$$

with ``z_m = y_m`` (the model's lift from its start). Closing stage: the same with the
sensitivity ``q`` and the model starting at the return point ``y_m(0) = y_3``, ``v = 0``;
the thesis prints the input as ``z_m - int z(0) dt``; differentiating the model with respect
to ``C_m`` gives ``M q'' + C_m q' + K_p q = z_m'``, i.e. ``M q' = (z_m - z_m(0)) - C_m q -
K_p int q`` with the initial value ``z_m(0)`` itself, not its integral (a constant
integrated over time would drive q without bound). See docs/CONTROL.md.

Discrete-time implementation at the bench's 40 us sample rate: the model and filter states
``(y_m, v_m, int p, p)`` advance one sample by RK4 with ``C_m`` held over the sample (the pulse
edge splits its sample exactly); ``C_m`` then takes one Euler step of (3.17) with the sample's
error. Only samples inside the window adapt.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class WindowResult(eqx.Module):
    """Result of one identification window."""

    c: jnp.ndarray  # estimate after the window, N s/m
    rms_error: jnp.ndarray  # RMS of e over the window, m
    n: jnp.ndarray  # samples in the window
    model_lift: jnp.ndarray  # y_m on the window's samples (NaN outside), m
    error: jnp.ndarray  # e on the window's samples (NaN outside), m
    c_trace: jnp.ndarray  # C_m after each sample
    sensitivity: jnp.ndarray  # p (or q) = de/dC_m on the window's samples, m/(N s/m)
    t: jnp.ndarray  # the window's sample times, s
    weight: jnp.ndarray  # each sample's weight in the window: 1 inside, 0 outside (ramp: end)


def _rhs(s, c, mass, k_p, force, y0):
    y, v, pi, p = s[0], s[1], s[2], s[3]
    a = (force - c * v - k_p * y) / mass
    dp = ((y - y0) - c * p - k_p * pi) / mass
    return jnp.stack([v, a, p, dp])


def _rk4(s, h, c, mass, k_p, force, y0):
    k1 = _rhs(s, c, mass, k_p, force, y0)
    k2 = _rhs(s + 0.5 * h * k1, c, mass, k_p, force, y0)
    k3 = _rhs(s + 0.5 * h * k2, c, mass, k_p, force, y0)
    k4 = _rhs(s + h * k3, c, mass, k_p, force, y0)
    return s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _root(ms):
    """``sqrt(ms)`` of a mean square, with derivative 0 where ``ms`` is 0 (an empty window:
    the plain square root's derivative there is 0/0, NaN in forward mode)."""
    pos = ms > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, ms, 1.0)), 0.0)


def mit_window(
    t,
    lift,
    *,
    t0,
    t_end,
    t_pulse_end,
    y0,
    c0,
    gamma,
    v0=0.0,
    mass,
    k_p,
    f_pulse,
    f_free,
    n_window: int,
    adapt=True,
    ramp: bool = False,
):
    """Run the MIT rule over one window of a measured lift trace.

    **Arguments:**

    - `t`, `lift`: the cycle's sample times (s, uniform) and measured lift (m).
    - `t0`, `t_end`: window start (the model starts here) and end, s.
    - `t_pulse_end`: end of the model's pulse force, s (<= t0 for the closing stage).
    - `y0`, `v0`: the model's initial lift and velocity (0, 0 at the start point; y_3, 0 at
      the return point; or a measured state later in the return), m and m/s. The filter
      input is ``z_m - z_m(0)`` whatever the initial velocity (q(0) = q'(0) = 0).
    - `c0`: the estimate before the window; `gamma`: adaptive gain (N s/m per s per m^2 of
      p e, SI); `adapt`: False runs the model without adapting (for plots and errors).
    - `mass`, `k_p`: the model's M, K_p; `f_pulse`, `f_free`: its constant force during and
      after the pulse, N (preload included, Eq. 3.1).
    - `n_window`: static number of samples scanned (the longest window).
    - `ramp`: static; False (default) a sample is in the window or not; True the window's end
      is a linear ramp of one sample, weight ``clip((t_end - t_j) / dt + 1/2, 0, 1)`` on the
      adaptation step and the error, so that the estimate is continuous in ``t_end`` (for
      gradients through the loop; docs/TUNING.md).
    """
    dt = t[1] - t[0]
    k0 = jnp.floor((t0 - t[0]) / dt).astype(jnp.int32) + 1
    k0 = jnp.clip(k0, 0, t.shape[0] - n_window)
    y_w = jax.lax.dynamic_slice(lift, (k0,), (n_window,))
    t_w = t[0] + (k0 + jnp.arange(n_window)) * dt
    if ramp:
        wgt = jnp.where(t_w > t0, jnp.clip((t_end - t_w) / dt + 0.5, 0.0, 1.0), 0.0)
        inside = wgt > 0.0
    else:
        inside = (t_w <= t_end) & (t_w > t0)
        wgt = inside.astype(jnp.float64)
    s0 = jnp.stack([jnp.asarray(y0, dtype=jnp.float64), jnp.asarray(v0, dtype=jnp.float64),
                    jnp.float64(0.0), jnp.float64(0.0)])

    def step(carry, xs):
        s, c, t_prev = carry
        tj, yj, inj, wj = xs
        split = jnp.clip(t_pulse_end, t_prev, tj)
        s1 = _rk4(s, split - t_prev, c, mass, k_p, f_pulse, y0)
        s2 = _rk4(s1, tj - split, c, mass, k_p, f_free, y0)
        e = yj - s2[0]
        if ramp:
            c_new = c - gamma * s2[3] * e * dt * wj * adapt
        else:
            c_new = jnp.where(inj & adapt, c - gamma * s2[3] * e * dt, c)
        return (s2, c_new, tj), (s2[0], e, c_new, s2[3])

    (_, c_end, _), (ym, e, c_tr, sens) = jax.lax.scan(step, (s0, c0, t0),
                                                      (t_w, y_w, inside, wgt))
    n = jnp.sum(inside)
    if ramp:
        rms = _root(jnp.sum(wgt * e * e) / jnp.maximum(jnp.sum(wgt), 1.0))
    else:
        rms = _root(jnp.sum(jnp.where(inside, e * e, 0.0)) / jnp.maximum(n, 1))
    nan = jnp.nan
    return WindowResult(
        c=c_end,
        rms_error=rms,
        n=n,
        model_lift=jnp.where(inside, ym, nan),
        error=jnp.where(inside, e, nan),
        c_trace=c_tr,
        sensitivity=jnp.where(inside, sens, nan),
        t=t_w,
        weight=wgt,
    )

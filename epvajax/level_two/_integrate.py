"""The level-two model integrated with diffrax: the same equations, no closed forms.

Independent of ``_model.py``'s closed forms: each stage's vector field is integrated by an
adaptive Runge-Kutta solver (Tsit5), and the state-dependent stage ends (the first peak,
Eq. 3.1 -> 3.2, and the seat) are found by diffrax events with a root finder. The dwell
keeps the nonlinear lock law (3.4) and stage III the nonlinear damper (3.6), with the
damper onset y = p_1 inside the vector field. Used to test the closed forms.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import optimistix as optx

from ._model import LevelTwoParams, damper_excess_force, lock_force

_SPAN = 40e-3  # longest stage searched for an event, s


class LevelTwoSolution(eqx.Module):
    """Event times and states of one cycle from diffrax, plus dense segment solutions."""

    t_start: jnp.ndarray
    t_pulse_end: jnp.ndarray
    t_peak: jnp.ndarray
    y_max: jnp.ndarray
    t_return: jnp.ndarray
    y_return: jnp.ndarray
    t_seat: jnp.ndarray
    v_seat: jnp.ndarray
    segments: tuple

    def lift(self, t):
        """Lift at times ``t`` (s), from the dense segment solutions; 0 when seated."""
        t = jnp.asarray(t, dtype=jnp.float64)
        pulse, coast, dwell, ret = self.segments
        bounds = (
            (self.t_start, self.t_pulse_end, pulse),
            (self.t_pulse_end, self.t_peak, coast),
            (self.t_peak, self.t_return, dwell),
            (self.t_return, self.t_seat, ret),
        )
        y = jnp.zeros_like(t)
        for a, b, sol in bounds:
            tc = jnp.clip(t, sol.t0, sol.t1)
            ys = jnp.vectorize(lambda s, sol=sol: sol.evaluate(s)[0])(tc)
            y = jnp.where((t >= a) & (t < b), ys, y)
        return y


def _solve(field, t0, t1, y0, args, event=None, rtol=1e-10, atol=1e-13):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Tsit5(),
        t0=t0,
        t1=t1,
        dt0=1e-6,
        y0=y0,
        args=args,
        saveat=diffrax.SaveAt(t1=True, dense=True),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        event=event,
        max_steps=100_000,
    )


def _linear(t, s, args):
    p2, c, f = args
    y, v = s[0], s[1]
    return jnp.stack([v, (f - c * v - p2.k_p * y) / p2.mass])


def _dwell(t, s, args):
    p2, y_i = args
    y, v = s[0], s[1]
    f = lock_force(p2, y, y_i) - p2.k_p * (y + p2.delta_p) - p2.c_dwell * v
    return jnp.stack([v, f / p2.mass])


def _closing(t, s, args):
    p2 = args
    y, v = s[0], s[1]
    f = p2.f_free - p2.c_f2 * v - p2.k_p * y + damper_excess_force(p2, y, v)
    return jnp.stack([v, f / p2.mass])


def integrate_level_two(p2: LevelTwoParams, lag, on_time, rtol=1e-10, atol=1e-13):
    """Integrate one level-two cycle stage by stage with diffrax (Tsit5, events).

    Same arguments as :func:`epvajax.level_two.level_two_cycle`. Returns a
    :class:`LevelTwoSolution`.
    """
    lag = jnp.asarray(lag, dtype=jnp.float64)
    on_time = jnp.asarray(on_time, dtype=jnp.float64)
    t_start = p2.dt1
    t_release = on_time + p2.dt_off
    t_pe = jnp.maximum(jnp.minimum(lag + p2.dt2, t_release), t_start)
    z0 = jnp.zeros(2)
    pulse = _solve(_linear, t_start, t_pe, z0, (p2, p2.c_f1, p2.f_pulse), rtol=rtol, atol=atol)
    s_pe = pulse.ys[-1]
    peak_event = diffrax.Event(
        lambda t, y, args, **kw: y[1], root_finder=optx.Newton(rtol=1e-12, atol=1e-14)
    )
    coast = _solve(
        _linear, t_pe, t_pe + _SPAN, s_pe, (p2, p2.c_f1, p2.f_free), peak_event, rtol, atol
    )
    t_peak = coast.ts[-1]
    y_max = coast.ys[-1][0]
    t_ret = jnp.maximum(t_peak, t_release)
    dwell = _solve(
        _dwell, t_peak, t_ret, jnp.stack([y_max, 0.0]), (p2, y_max), rtol=rtol, atol=atol
    )
    s_ret = jnp.where(t_release > t_peak, dwell.ys[-1], jnp.stack([y_max, 0.0]))
    seat_event = diffrax.Event(
        lambda t, y, args, **kw: y[0], root_finder=optx.Newton(rtol=1e-12, atol=1e-14)
    )
    ret = _solve(_closing, t_ret, t_ret + _SPAN, s_ret, p2, seat_event, rtol, atol)
    return LevelTwoSolution(
        t_start=t_start,
        t_pulse_end=t_pe,
        t_peak=t_peak,
        y_max=y_max,
        t_return=t_ret,
        y_return=s_ret[0],
        t_seat=ret.ts[-1],
        v_seat=ret.ys[-1][1],
        segments=(pulse, coast, dwell, ret),
    )

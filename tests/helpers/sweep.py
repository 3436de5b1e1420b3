"""A stand-in model for testing the sweep machinery, and its exact solution.

The stand-in is a damped oscillator M x'' + C_f x' + K_p x = F(t), F = (P_supply - P_atm)
A_p while solenoid 1 is on (t < on_time), solved with diffrax Tsit5 (``throw=False``). It
is small enough to compile in a second, yet like the real model it is an adaptive solve
under vmap whose step count depends on the parameters: a very stiff spring exhausts
``max_steps`` (a ``diffrax`` failure reported per member), and ``mass < 1 mg`` raises through
``eqx.error_if`` (a failure of the whole vmapped chunk).

Used by the sweep tests and their subprocess scripts (``from tests.helpers.sweep import``).
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

import epvajax
from epvajax.sweeps import SweepModel

MAX_STEPS = 2048
#: One entry per trace of a point function (tests count compilations with it).
TRACES = []
N_SAMPLES_MAX = 4096

#: A small grid for the multi-device and multi-process tests: 2 x 2 x 2 x 3 = 24 points
#: times 3 variations (the stiff one exhausts max_steps); 72 rows, 12 of them invalid.
SHARDING_GRID = {
    "axes": {"supply_psi": [30, 40], "period_ms": [24, 40], "duty": [0.25, 0.3],
             "lag_ms": [3, 5.5, 8]},
    "variations": [{"name": "base"}, {"name": "soft", "k_p": 12000.0},
                   {"name": "stiff", "k_p": 1e10}],
}


def _force(t, params, drive):
    area = jnp.pi * params.r_p**2
    return jnp.where(t < drive.on_time, (drive.supply - params.p_atm) * area, 0.0)


@functools.lru_cache(maxsize=None)
def oscillator_point_fn(cycles: int, dt: float, max_period: float):
    """The stand-in's ``make_point_fn`` (:class:`epvajax.SweepModel`): peak lift, its time
    and the lift integral over one period from rest, sampled every ``dt`` s."""
    n = min(N_SAMPLES_MAX, int(np.floor(cycles * max_period / dt + 1e-9)))

    def point(params, drive):
        TRACES.append(1)
        m = eqx.error_if(params.mass, params.mass < 1e-6, "mass must be >= 1 mg")

        def f(t, y, args):
            x, v = y[0], y[1]
            a = (_force(t, params, drive) - params.c_f * v - params.k_p * x) / m
            return jnp.stack([v, a])

        t1 = drive.period
        ts = jnp.minimum(jnp.arange(n, dtype=jnp.float64) * dt, t1)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(f),
            diffrax.Tsit5(),
            0.0,
            t1,
            dt0=1e-5,
            y0=jnp.zeros(2),
            saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=diffrax.PIDController(
                rtol=1e-8, atol=1e-10, jump_ts=jnp.stack([drive.on_time])
            ),
            max_steps=MAX_STEPS,
            throw=False,
        )
        x = sol.ys[:, 0]
        valid = jnp.arange(n, dtype=jnp.float64) * dt < t1
        xm = jnp.where(valid, x, -jnp.inf)
        k = jnp.argmax(xm)
        return dict(
            peak_lift=xm[k],
            peak_time=k * dt,
            lift_integral=jnp.sum(jnp.where(valid, x, 0.0)) * dt,
            result=sol.result._value,
        )

    return point


def standin_params():
    """Underdamped stand-in parameters (zeta = 0.45) on top of the default preset."""
    return epvajax.replace_params(
        epvajax.default_params(), mass=0.1, c_f=40.0, k_p=20000.0, r_p=0.02
    )


def oscillator_model() -> SweepModel:
    """The stand-in as a :class:`epvajax.SweepModel` (columns in mm, ms, mm ms)."""
    return SweepModel(
        name="oscillator-standin",
        make_point_fn=oscillator_point_fn,
        columns=(
            ("peak_lift", "peak_lift_mm", 1e3),
            ("peak_time", "peak_time_ms", 1e3),
            ("lift_integral", "lift_integral_mm_ms", 1e6),
        ),
        finite=("peak_lift",),
    )


def exact_lift(t, m, c, k, force, on_time):
    """Closed-form response to a force pulse on [0, on_time) from rest (underdamped)."""
    wn = np.sqrt(k / m)
    z = c / (2 * np.sqrt(k * m))
    wd = wn * np.sqrt(1 - z**2)

    def step(s):
        s = np.maximum(s, 0.0)
        return 1 - np.exp(-z * wn * s) * (np.cos(wd * s) + z / np.sqrt(1 - z**2) * np.sin(wd * s))

    return force / k * (step(t) - np.where(t >= on_time, step(t - on_time), 0.0))

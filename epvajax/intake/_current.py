"""Solenoid-current traces for the level-two plant (which has no solenoid model).

The level-two model knows each solenoid only by its total delay (Sec. 3.2.3): the valve
force starts ``dt`` after the command. A bench measures the delay from the coil current,
which "rises in two steps": an electrical rise to a first peak (the armature starts to
move), a dip while the moving armature's back-EMF opposes the supply, and a second rise
after the armature reaches its stop (the magnetic delay). This module draws that shape so
that the delay detector of :mod:`epvajax.intake._detect` sees what it would see on the
bench or on the level-one model's current (``Trace.sol1_current``), with the valley of the
dip at the command time plus the solenoid's delay.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp


class CurrentShape(eqx.Module):
    """Shape of a synthetic solenoid current (SI). Defaults read off the level-one
    solenoid at the ``bench`` preset (12 V, ~2.4 A hold, first peak at ~58% of the delay,
    ~35% dip, ~0.5 ms release)."""

    i_hold: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(2.4))  # A
    tau_on: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(2.2e-3))  # s
    tau_off: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.5e-3))  # s
    electrical_fraction: jnp.ndarray = eqx.field(
        default_factory=lambda: jnp.float64(0.58)
    )  # first peak / delay
    dip: jnp.ndarray = eqx.field(default_factory=lambda: jnp.float64(0.35))  # valley/peak drop


def solenoid_current(t, t_on, t_off, delay, shape: CurrentShape | None = None):
    """Coil current at times ``t`` for a command on over ``[t_on, t_off)`` (A).

    The valley of the dip is at ``t_on + delay`` (the armature at its stop); the first
    peak at ``t_on + electrical_fraction * delay``. Smooth at the peak, a kink at the valley
    (the armature's stop).
    """
    sh = CurrentShape() if shape is None else shape
    t = jnp.asarray(t, dtype=jnp.float64)
    s = t - t_on
    t_e = sh.electrical_fraction * delay
    i_rise = sh.i_hold * (1.0 - jnp.exp(-jnp.maximum(s, 0.0) / sh.tau_on))
    i_peak = sh.i_hold * (1.0 - jnp.exp(-t_e / sh.tau_on))
    i_valley = (1.0 - sh.dip) * i_peak
    u = jnp.clip((s - t_e) / jnp.maximum(delay - t_e, 1e-9), 0.0, 1.0)
    # the dip steepens as the armature speeds up (zero slope at the peak) ...
    i_dip = i_peak - (i_peak - i_valley) * u * u
    # ... and ends in a kink when it hits its stop: the back-EMF vanishes and the RL rise
    # resumes from i_valley at the closed gap's slower rate (as the level-one current does).
    r = jnp.maximum(s - delay, 0.0)
    tau2 = 2.0 * sh.tau_on
    i_after = sh.i_hold - (sh.i_hold - i_valley) * jnp.exp(-r / tau2)
    i = jnp.where(s < t_e, i_rise, jnp.where(s < delay, i_dip, i_after))
    i = jnp.where(s < 0.0, 0.0, i)
    # release: exponential decay from the value at the off command
    i_at_off = jnp.where(
        t_off - t_on < t_e,
        sh.i_hold * (1.0 - jnp.exp(-jnp.maximum(t_off - t_on, 0.0) / sh.tau_on)),
        jnp.where(
            t_off - t_on < delay,
            i_peak,
            sh.i_hold - (sh.i_hold - i_valley) * jnp.exp(-(t_off - t_on - delay) / tau2),
        ),
    )
    i_dec = i_at_off * jnp.exp(-jnp.maximum(t - t_off, 0.0) / sh.tau_off)
    return jnp.where(t >= t_off, i_dec, i)

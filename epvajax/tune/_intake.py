"""The intake loop as a differentiable function of its tunable settings (thesis Ch. 5).

- :class:`IntakeProblem`: the plant, the estimator's model, the base settings and the
  reference :class:`~epvajax.intake.Schedule` of a tuning or an evaluation;
- :func:`to_unconstrained` / :func:`from_unconstrained`: the tunable settings as a dict
  of logarithms (every tuned value is positive), mapped into
  :class:`~epvajax.intake.IntakeSettings`;
- :func:`rollout`: the loop over a batch of disturbance keys (``vmap`` of a ``lax.scan``
  whose cycle is checkpointed, so that reverse mode stores one cycle's state per cycle).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from ..intake import Command, IntakeSettings, Schedule, controller_update, initial_controller

#: Settings tuned by default on a lift-only reference sequence: the MIT gains (both modes,
#: both windows), the lift PI, the feedforward's step transfer and the switch thresholds.
LIFT_TUNABLE = ("gamma1_open", "gamma2_open", "gamma1_closed", "gamma2_closed", "kp_lift",
                "ki_lift", "slope_memory", "slope_prior", "conv_tol", "noise_factor")
#: Added when the sequence has timing references (opening, closing).
TIMING_TUNABLE = ("kp_open", "ki_open", "kp_close", "ki_close")
#: Tunable on request (``free``), not by default: the lift PI's sensitivity floor, as a
#: fraction of the model's largest sensitivity (it also sets where the exact feedforward
#: turns into the floored line; its derivative passes the saturation point exactly to first
#: order, docs/TUNING.md).
FLOOR_TUNABLE = ("lift_gain_floor",)
#: Start of a tuned value whose hand value is 0 (a log cannot start at 0): kp gains
#: (dimensionless loop gain, small against ki = 0.5), the step transfer's memory (cycles).
ZERO_START = {"kp_lift": 0.01, "kp_open": 0.01, "kp_close": 0.01, "slope_memory": 1.0}
#: Signed settings, tuned linearly: ``theta = value / scale``. ``slope_mean``, the step
#: transfer's prior mean slope (s/m, i.e. ms of lag per mm of lift), on a scale of 1 s/m:
#: the level-one plant's lift-against-lag mismatch is a fraction of the model's own slope
#: (about 0.5 s/m at 1200 rpm), so Adam's steps of 0.05 move it by a few percent of it.
LINEAR_TUNABLE = {"slope_mean": 1.0}


class IntakeProblem(eqx.Module):
    """What a closed-loop cost runs: the plant, the estimator's level-two ``model``, the
    base ``settings`` (the hand settings; tuned values replace some), the reference
    ``schedule`` (``per`` closed-loop cycles per step), the default solenoid-1 on-time (s)
    and the cycles per run."""

    plant: object
    model: object
    settings: IntakeSettings
    schedule: Schedule
    on_time: jnp.ndarray
    n_cycles: int = eqx.field(static=True)
    per: int = eqx.field(static=True)


def to_unconstrained(settings: IntakeSettings, names) -> dict:
    """The tunable values of ``settings`` as ``{name: log(value)}`` (a value of 0 starts at
    ``ZERO_START[name]``; a signed name of :data:`LINEAR_TUNABLE` as ``value / scale``)."""
    out = {}
    for k in names:
        v = float(getattr(settings, k))
        if k in LINEAR_TUNABLE:
            out[k] = jnp.float64(v / LINEAR_TUNABLE[k])
            continue
        if v <= 0:
            v = ZERO_START.get(k, 1e-3)
        out[k] = jnp.log(jnp.float64(v))
    return out


def from_unconstrained(theta: dict, settings: IntakeSettings, *, smooth: bool) -> IntakeSettings:
    """``settings`` with ``exp(theta[name])`` (``scale * theta[name]`` for a name of
    :data:`LINEAR_TUNABLE`) put in for each tuned name, and the loop's smoothing
    (``IntakeSettings.smooth``) on or off."""
    keys = list(theta)
    vals = tuple(theta[k] * LINEAR_TUNABLE[k] if k in LINEAR_TUNABLE else jnp.exp(theta[k])
                 for k in keys)
    s = eqx.tree_at(lambda q: tuple(getattr(q, k) for k in keys), settings, vals)
    return s if s.smooth == smooth else _with_smooth(s, smooth)


def _with_smooth(s: IntakeSettings, smooth: bool) -> IntakeSettings:
    """A copy of ``s`` with the static ``smooth`` flag set."""
    fields = {f.name: getattr(s, f.name) for f in dataclasses.fields(s)}
    fields["smooth"] = smooth
    return IntakeSettings(**fields)


def _run_one(problem: IntakeProblem, settings: IntakeSettings, key, checkpoint: bool):
    """One run of the loop (as :func:`epvajax.intake.run_loop`), each cycle checkpointed."""
    plant = problem.plant
    t = jnp.arange(plant.n_samples) * plant.dt
    k_init, k_run = jax.random.split(key)
    ps0 = plant.init(k_init)
    cs0 = initial_controller(settings, problem.model, problem.on_time)
    keys = jax.random.split(k_run, problem.n_cycles)

    def body(carry, k):
        ps, cs = carry
        cmd = Command(t_on1=cs.cmd_on1, lag=cs.cmd_lag, t_off1=cs.cmd_off1)
        ps, meas = plant.step(ps, cmd, k)
        cs, rec = controller_update(settings, problem.model, cs, t, meas, problem.schedule,
                                    problem.on_time, problem.n_cycles)
        keep = ("closed", "reference", "peak", "lag", "t_on1", "t_off1", "opening",
                "closing", "opening_reference", "closing_reference", "c_f1", "c_f2",
                "feedforward_slope")
        return (ps, cs), {k_: rec[k_] for k_ in keep}

    if checkpoint:
        body = jax.checkpoint(body)
    _, rec = jax.lax.scan(body, (ps0, cs0), keys)
    return rec


def rollout(problem: IntakeProblem, settings: IntakeSettings, keys, *, checkpoint=True):
    """The loop over a batch of PRNG ``keys`` (one run each, vmapped). **Returns** the
    per-cycle records ``(runs, cycles)`` (SI): closed, reference, peak, lag, S1 on/off,
    true opening/closing and their references, the estimates, the step transfer's slope."""
    return jax.vmap(lambda k: _run_one(problem, settings, k, checkpoint))(keys)

"""The step transfer's prior mean slope calibrated on the tuning plant (thesis Sec. 5.3).

The intake loop's step transfer (``IntakeSettings.slope_memory`` / ``slope_prior`` /
``slope_mean``) fits the feedforward's lag
error, ``lag - delta1o(y_peak)``, against the measured lift and moves the lift integrator
by the slope times each reference step. Before the loop has seen two lifts (the first
step of the sequence, 9 -> 6 mm, L1729-L1737) the slope is the prior mean alone, so a
plant whose lift against the lag differs in slope from the level-two model's misses the
first new reference by the whole mismatch. :func:`calibrate_slope_mean` learns that mean
from the loop itself: it runs the hard loop on the tuning seeds (< 10000) and takes the
runs' mean of the slope fitted by the end of the sequence (every lift of it seen), with
the prior centred on the previous round's value, so that the prior's shrinkage fades
round by round (a fixed point: the slope the data give when the prior agrees with them).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from ._cost import cost_terms
from ._intake import IntakeProblem, rollout


@eqx.filter_jit
def hard_records(problem, settings, keys):
    """The hard loop's records over ``keys``: one jitted function for the calibration and
    every evaluation, so that problems and settings of the same shapes (a scaled plant,
    other gains passed as arrays) reuse the compiled program."""
    return rollout(problem, settings, keys, checkpoint=False)


@eqx.filter_jit
def hard_records_plants(problems, settings, keys):
    """:func:`hard_records` vmapped over a stack of problems (:func:`stack_problems`;
    leading axis the plant): one call for the same case on several plants."""
    arrays, static = eqx.partition(problems, eqx.is_array)
    return jax.vmap(lambda a: rollout(eqx.combine(a, static), settings, keys,
                                      checkpoint=False))(arrays)


def stack_problems(problems):
    """Problems of the same shapes stacked on a leading axis (their array leaves)."""
    arrays = [eqx.filter(p, eqx.is_array) for p in problems]
    static = eqx.filter(problems[0], eqx.is_array, inverse=True)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *arrays)
    return eqx.combine(stacked, static)


def _round_records(problems, settings, keys) -> dict:
    """The hard loop's records of one round, ``(runs, cycles)``; for several plants their
    runs one after the other (``plants x runs``)."""
    if len(problems) == 1:
        return jax.device_get(hard_records(problems[0], settings, keys))
    rec = jax.device_get(hard_records_plants(stack_problems(problems), settings, keys))
    return {k: np.reshape(v, (-1,) + v.shape[2:]) for k, v in rec.items()}


def _final_slopes(rec) -> np.ndarray:
    """Per run, the step transfer's slope (s/m) at the last closed-loop cycle."""
    closed = np.asarray(rec["closed"]).astype(bool)
    slope = np.asarray(rec["feedforward_slope"])
    out = np.full(closed.shape[0], np.nan)
    for r in range(closed.shape[0]):
        idx = np.where(closed[r] & np.isfinite(slope[r]))[0]
        if idx.size:
            out[r] = slope[r, idx[-1]]
    return out


def hard_cost(rec, problem, weights=(1.0, 1.0, 0.01)) -> float:
    """The closed-loop cost (default weights) of a batch of hard-loop records."""
    t = cost_terms({k: jnp.asarray(v) for k, v in rec.items()}, problem.per,
                   problem.schedule.lift.shape[0])
    return float(weights[0] * t.steady + weights[1] * t.first + weights[2] * t.effort)


def calibrate_slope_mean(problem: IntakeProblem, keys, *, rounds: int = 2,
                         weights=(1.0, 1.0, 0.01)):
    """The step transfer's prior mean ``slope_mean`` (s/m) learned on ``problem``'s plant.

    **Arguments:** `problem` an :class:`~epvajax.tune.IntakeProblem` whose settings have
    the step transfer on (``slope_memory`` > 0), or a list of problems of the same shapes
    and settings (the same case on several tuning plants, e.g. scaled ones: the plants
    vmapped, the mean taken over every plant's runs); `keys` the tuning batch's PRNG keys
    (:func:`~epvajax.tune.seed_keys` of seeds < 10000); `rounds` >= 1 runs of the hard
    loop, each with the prior centred on the last round's mean slope (the first on the
    settings' own ``slope_mean``); `weights` of the cost reported per round.

    **Returns:** ``(slope_mean, history)``: the last round's mean over the runs of the
    slope fitted by the last closed-loop cycle (s/m), and per round a dict of ``prior``
    (the slope_mean run with), ``slopes`` (per run), ``hard_cost`` (the hard loop's cost
    of the round) and ``switched`` (the runs that reached closed loop). Refuses
    (:class:`~epvajax.EpvaError`) settings without a step transfer
    and a batch in which no run reached closed loop.
    """
    problems = [problem] if isinstance(problem, IntakeProblem) else list(problem)
    s = problems[0].settings
    if not float(s.slope_memory) > 0:
        raise EpvaError("calibrate_slope_mean: the step transfer is off (slope_memory 0)")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise EpvaError(f"calibrate_slope_mean: rounds must be an integer >= 1, got {rounds!r}")
    mean, history = float(s.slope_mean), []
    for _ in range(rounds):
        # an array, not a float: one compiled program for every round
        si = dataclasses.replace(s, slope_mean=jnp.float64(mean), smooth=False)
        rec = _round_records(problems, si, keys)
        slopes = _final_slopes(rec)
        if not np.isfinite(slopes).any():
            raise EpvaError("calibrate_slope_mean: no run of the batch reached closed loop")
        history.append(dict(prior=mean, slopes=slopes.tolist(),
                            hard_cost=hard_cost(rec, problems[0], weights),
                            switched=int(np.isfinite(slopes).sum())))
        mean = float(np.nanmean(slopes))
    return mean, history

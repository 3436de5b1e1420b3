"""The closed-loop cost of the intake loop on the chapter-5 reference sequence.

Over a batch of disturbance draws of the bench variation model (``vmap`` over PRNG keys,
one per seed), the cost of Sec. 5.3's sequence 9-6-10-7-9 mm (thesis L1729-L1737) is

$$J = w_s \\overline{e_{ss}^2} + w_f \\overline{e_{1}^2} + w_u \\overline{\\Delta u^2}$$

with ``e_ss`` the lift error (mm) of the steady cycles (the second half of each step),
``e_1`` the error of the first closed-loop cycle after each of the four reference changes
(mm) and ``Delta u`` the cycle-to-cycle change of the solenoid commands (lag, S1 on and
off; ms): the solenoid effort. Means are over all (run, cycle) pairs of the batch.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax.numpy as jnp

from .._errors import EpvaError
from ..units import MM, MS
from ._intake import (
    FLOOR_TUNABLE,
    LIFT_TUNABLE,
    LINEAR_TUNABLE,
    TIMING_TUNABLE,
    from_unconstrained,
    rollout,
)
from ._seeds import tuning_seeds

#: The chapter-5 reference sequence (mm), Sec. 5.3 (L1729-L1737).
CH5_REFERENCES_MM = (9.0, 6.0, 10.0, 7.0, 9.0)
PLANTS = ("level_one", "level_two")


@dataclasses.dataclass(frozen=True)
class IntakeTuneSettings:
    """What :func:`~epvajax.tune.tune_intake` tunes, on what, and how.

    - `rpm`, `supply_psi`, `oil_psi`, `duty`: the operating point (thesis units; Sec. 5.3:
      80 psi air, 90 psi oil, 25 % duty).
    - `plant`: the plant the gains are for (``"level_one"`` or ``"level_two"``).
    - `tune_plant`: the plant the cost runs on: ``"level_two"`` (default; for a level-one
      `plant` the stand-in: the level-two plant of the level-one model reduction, the
      calibrated bench variation) or ``"level_one"`` (seconds per cycle).
    - `references_mm`, `cycles_per_step`: the sequence, closed-loop cycles per value;
      `open_cycles`: cycles allowed before the switch (None: ``min_open_cycles + 10``).
    - `runs`, `seeds`: disturbance draws per cost (seeds None: ``0 .. runs-1``; all < 10000).
    - `weights`: ``(w_s, w_f, w_u)`` of the cost (module doc); `free`: the tuned settings
      (None: :data:`LIFT_TUNABLE`, plus :data:`TIMING_TUNABLE` with timing references).
    - `iters`, `learning_rate`, `clip`: clipped Adam in the log space.
    - `opening_ms`, `closing_ms`: timing references (None: lift only).
    - `slope_rounds`: rounds of :func:`~epvajax.tune.calibrate_slope_mean` on the tuning
      plant before Adam (0: none); the step transfer's prior mean ``slope_mean`` then
      starts at the calibrated value (and is a gains file's setting).
    """

    rpm: float = 1200.0
    plant: str = "level_one"
    tune_plant: str = "level_two"
    supply_psi: float = 80.0
    oil_psi: float = 90.0
    duty: float = 0.25
    references_mm: tuple = CH5_REFERENCES_MM
    cycles_per_step: int = 10
    open_cycles: int | None = None
    runs: int = 8
    seeds: tuple | None = None
    weights: tuple = (1.0, 1.0, 0.01)
    free: tuple | None = None
    iters: int = 40
    learning_rate: float = 0.05
    clip: float = 1.0
    opening_ms: float | None = None
    closing_ms: float | None = None
    slope_rounds: int = 0

    def __post_init__(self):
        _check_settings(self)

    @property
    def seed_list(self) -> tuple:
        """The tuning seeds (checked: < 10000)."""
        return tuning_seeds(tuple(range(self.runs)) if self.seeds is None else self.seeds)

    @property
    def free_names(self) -> tuple:
        """The tuned settings' names."""
        if self.free is not None:
            return tuple(self.free)
        timing = self.opening_ms is not None or self.closing_ms is not None
        return LIFT_TUNABLE + (TIMING_TUNABLE if timing else ())


def _positive_int(name, v, lo=1):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise EpvaError(f"IntakeTuneSettings.{name} must be an integer >= {lo}, got {v!r}")


def _check_settings(ts: IntakeTuneSettings):
    """Refuse a bad :class:`IntakeTuneSettings` (one line naming the field)."""
    for name in ("rpm", "supply_psi", "learning_rate", "clip"):
        v = getattr(ts, name)
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise EpvaError(f"IntakeTuneSettings.{name} must be a finite number > 0, got {v!r}")
    if not 100 <= ts.rpm <= 12000:
        raise EpvaError(f"IntakeTuneSettings.rpm must be in [100, 12000], got {ts.rpm}")
    if not 0 < ts.duty < 1:
        raise EpvaError(f"IntakeTuneSettings.duty must be in (0, 1), got {ts.duty}")
    for name in ("plant", "tune_plant"):
        if getattr(ts, name) not in PLANTS:
            raise EpvaError(f"IntakeTuneSettings.{name} must be one of {PLANTS}, got "
                            f"{getattr(ts, name)!r}")
    _positive_int("runs", ts.runs)
    _positive_int("cycles_per_step", ts.cycles_per_step, 2)
    _positive_int("iters", ts.iters, 0)
    _positive_int("slope_rounds", ts.slope_rounds, 0)
    if ts.open_cycles is not None:
        _positive_int("open_cycles", ts.open_cycles)
    if len(ts.references_mm) < 2 or not all(0.5 <= float(r) <= 20 for r in ts.references_mm):
        raise EpvaError("IntakeTuneSettings.references_mm: at least two lifts in [0.5, 20] mm")
    w = tuple(ts.weights)
    if len(w) != 3 or not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) <= 0:
        raise EpvaError(f"IntakeTuneSettings.weights must be three finite numbers >= 0 "
                        f"(steady, first cycle, effort), not all 0, got {ts.weights!r}")
    if ts.seeds is not None and len(ts.seeds) != ts.runs:
        raise EpvaError(f"IntakeTuneSettings.seeds: {len(ts.seeds)} seeds for {ts.runs} runs")
    ts.seed_list  # noqa: B018 - the seed rule
    known = LIFT_TUNABLE + TIMING_TUNABLE + FLOOR_TUNABLE + tuple(LINEAR_TUNABLE)
    if ts.free is not None and (not ts.free or any(n not in known for n in ts.free)):
        bad = [n for n in ts.free if n not in known] or ["(none given)"]
        raise EpvaError(f"IntakeTuneSettings.free: {', '.join(map(str, bad))} not a tunable "
                        f"setting (one of {', '.join(known)})")


class CostTerms(NamedTuple):
    """The cost's terms (means over the batch) and hard figures for reports (mm, ms)."""

    steady: jnp.ndarray  # mean square steady error, mm^2
    first: jnp.ndarray  # mean square first-cycle error after the changes, mm^2
    effort: jnp.ndarray  # mean square command change, ms^2
    max_abs_first: jnp.ndarray  # mm
    within_0p5: jnp.ndarray  # fraction of (run, change) pairs within 0.5 mm
    switched: jnp.ndarray  # fraction of runs that reached closed loop


def _mean_sq(x, mask):
    x = jnp.where(mask, x, 0.0)  # double where: no NaN in the unused branch's gradient
    return jnp.sum(jnp.where(mask, x * x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def cost_terms(rec, per: int, n_steps: int) -> CostTerms:
    """The :class:`CostTerms` of a batch of records of :func:`~epvajax.tune.rollout`
    (``(runs, cycles)`` arrays, SI), ``per`` closed-loop cycles per step, ``n_steps``
    reference values."""
    closed = rec["closed"].astype(bool)
    jc = jnp.cumsum(closed, axis=1) - 1
    pos, step = jc % per, jc // per
    valid = closed & (step < n_steps)
    err = (rec["reference"] - rec["peak"]) / MM
    err = jnp.where(valid, err, 0.0)
    first = valid & (pos == 0) & (step >= 1)
    steady = valid & (pos >= per // 2)
    both = valid[:, 1:] & valid[:, :-1]
    du = [jnp.diff(rec[k], axis=1) / MS for k in ("lag", "t_on1", "t_off1")]
    effort = sum(_mean_sq(d, both) for d in du)
    a1 = jnp.where(first, jnp.abs(err), 0.0)
    return CostTerms(
        steady=_mean_sq(err, steady), first=_mean_sq(err, first), effort=effort,
        max_abs_first=jnp.max(a1),
        within_0p5=jnp.sum(first & (a1 <= 0.5)) / jnp.maximum(jnp.sum(first), 1),
        switched=jnp.mean(jnp.any(closed, axis=1)),
    )


def intake_cost(theta: dict, problem, keys, weights, *, smooth: bool = True):
    """The batch-averaged closed-loop cost (module doc) at the tuned values ``theta``
    (``{name: log(value)}``, :func:`~epvajax.tune.to_unconstrained`).

    **Arguments:** `theta`; `problem` an :class:`~epvajax.tune.IntakeProblem`; `keys` the
    PRNG keys of the batch (common random numbers: the same keys for every ``theta``);
    `weights` ``(w_s, w_f, w_u)``; `smooth` the loop's smoothing (docs/TUNING.md).

    **Returns:** ``(cost, CostTerms)``. Differentiable in ``theta`` (``jax.grad`` with
    ``has_aux=True``).
    """
    s = from_unconstrained(theta, problem.settings, smooth=smooth)
    rec = rollout(problem, s, keys)
    terms = cost_terms(rec, problem.per, problem.schedule.lift.shape[0])
    w = jnp.asarray(weights, dtype=jnp.float64)
    return w[0] * terms.steady + w[1] * terms.first + w[2] * terms.effort, terms


@functools.lru_cache(maxsize=8)
def _bench_case(rpm, supply_psi, oil_psi, duty):
    """The calibrated variation and the level-one model reduction at the bench preset
    (cached: tens of seconds)."""
    from .. import default_params
    from ..intake import calibrate_variation, level_one_model

    p = default_params("bench")
    var, vinfo = calibrate_variation(p, rpm, supply_psi=supply_psi, oil_psi=oil_psi, duty=duty)
    model, minfo = level_one_model(p, rpm, supply_psi, oil_psi, duty, vinfo["lag"] / MS)
    return p, var, vinfo, model, minfo

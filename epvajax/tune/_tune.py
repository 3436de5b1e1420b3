"""``tune_intake``: the intake loop's settings tuned by gradients through the closed loop,
and ``evaluate_intake``: the hard loop judged on evaluation seeds (>= 10000)."""

from __future__ import annotations

import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import OperatingPoint
from ..intake import CurrentShape, LevelOnePlant, LevelTwoPlant, Schedule, level_one_settings
from ..intake._reduction import SLOPE_MEMORY
from ..units import BENCH_DT, MM, MS, rpm_to_period_s
from ._cost import IntakeTuneSettings, _bench_case, cost_terms, intake_cost
from ._intake import IntakeProblem, from_unconstrained, to_unconstrained
from ._optimize import optimize
from ._prior import (
    calibrate_slope_mean,
    hard_cost,
    hard_records,
    hard_records_plants,
    stack_problems,
)
from ._result import TuneResult
from ._seeds import evaluation_seeds


def _schedule(refs_mm, per, opening_ms=None, closing_ms=None):
    n = len(refs_mm)
    nan = jnp.full(n, jnp.nan)
    return Schedule(
        lift=jnp.asarray(refs_mm, dtype=jnp.float64) * MM,
        opening=nan if opening_ms is None else jnp.full(n, opening_ms * MS),
        closing=nan if closing_ms is None else jnp.full(n, closing_ms * MS),
        per=jnp.asarray(per), open_lift=jnp.float64(refs_mm[0] * MM))


def intake_problem(ts: IntakeTuneSettings, *, plant: str | None = None, params=None,
                   variation=None, cycles_per_step: int | None = None,
                   adjoint=None) -> IntakeProblem:
    """The :class:`IntakeProblem` of the bench case at ``ts.rpm`` (Sec. 5.3): the bench
    preset, its calibrated variation (:func:`~epvajax.intake.calibrate_variation`) and the
    level-one model reduction as the estimator's model, the hand settings
    :func:`~epvajax.intake.level_one_settings`.

    `plant` (default ``ts.tune_plant``): ``"level_one"`` the level-one plant;
    ``"level_two"`` the stand-in, the level-two plant of the reduced model (its coil
    currents end the pulse at the valley, so ``pulse_end_extra`` is 0 there). `params` a
    level-one :class:`epvajax.Params` in place of the bench preset (the reduction and the
    calibration stay the preset's); `variation` in place of the calibrated one;
    `cycles_per_step` in place of ``ts.cycles_per_step``; `adjoint` the level-one plant's
    derivative mode (``LevelOnePlant.adjoint``: None the reverse-mode adjoint of the
    solver layer, several times faster to run; ``"forward"`` diffrax's forward mode, which
    the forward-mode gradient of :func:`make_cost` needs: :func:`tune_intake` asks for it
    when it takes a gradient).
    """
    plant = ts.tune_plant if plant is None else plant
    p0, var, vinfo, model, minfo = _bench_case(float(ts.rpm), float(ts.supply_psi),
                                               float(ts.oil_psi), float(ts.duty))
    params = p0 if params is None else params
    var = var if variation is None else variation
    lag = vinfo["lag"]
    period_ms = rpm_to_period_s(ts.rpm) / MS
    drive = OperatingPoint(ts.supply_psi, period_ms, ts.duty, lag / MS,
                           oil_psi=ts.oil_psi).drive()
    n_samples = int(round(period_ms * MS / BENCH_DT))
    if plant == "level_one":
        pl = LevelOnePlant(params=params, drive=drive, variation=var, n_samples=n_samples,
                           dt=BENCH_DT, adjoint=adjoint)
        settings = level_one_settings(minfo, lag_init=lag)
    else:
        pl = LevelTwoPlant(p2=model, a_p=params.a_p, air_fraction=jnp.float64(
            minfo["air_fraction"]), variation=var, shape=CurrentShape(), n_samples=n_samples,
            dt=BENCH_DT)
        settings = level_one_settings(minfo, lag_init=lag, pulse_end_extra=0.0)
    per = ts.cycles_per_step if cycles_per_step is None else cycles_per_step
    n_open = settings.min_open_cycles + 10 if ts.open_cycles is None else ts.open_cycles
    return IntakeProblem(plant=pl, model=model, settings=settings,
                         schedule=_schedule(ts.references_mm, per, ts.opening_ms,
                                            ts.closing_ms),
                         on_time=jnp.float64(drive.on_time),
                         n_cycles=n_open + len(ts.references_mm) * per, per=per)


def seed_keys(seeds):
    """The PRNG keys of a batch of seeds (``jax.random.PRNGKey(seed)``, as
    :func:`~epvajax.intake.intake_run` draws them)."""
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def _value_and_jacfwd(f):
    """``x -> (f(x), grad f(x))`` by forward mode (one tangent per tuned value)."""

    def vg(th, *args):
        return f(th, *args), jax.jacfwd(f)(th, *args)

    return vg


@functools.lru_cache(maxsize=16)
def _jitted_cost(weights: tuple, smooth: bool, mode: str):
    """The jitted ``(theta, problem, keys) -> (cost, grad)`` and ``-> cost``, one pair per
    weights, smoothing and mode: the same function objects for every problem and batch, so
    that a second problem of the same shapes reuses the compiled program (minutes for the
    differentiated loop)."""
    f = lambda th, pr, k: intake_cost(th, pr, k, weights, smooth=smooth)[0]  # noqa: E731
    vg = eqx.filter_jit(_value_and_jacfwd(f) if mode == "forward" else jax.value_and_grad(f))
    return vg, eqx.filter_jit(f)


def make_cost(problem: IntakeProblem, keys, weights, *, smooth=True, mode="forward"):
    """The jitted ``theta -> (cost, grad)`` and ``theta -> cost`` of :func:`intake_cost`
    for one problem and batch; `mode` ``"forward"`` (default: a dozen tuned values, and a
    forward pass compiles and runs faster than the reverse pass through the loop) or
    ``"reverse"``. Compiled programs are shared between calls with the same weights,
    smoothing, mode, tuned names and shapes. **Returns** ``(value_and_grad, value)``."""
    if mode not in ("forward", "reverse"):
        raise EpvaError(f"make_cost: mode must be 'forward' or 'reverse', got {mode!r}")
    vg, v = _jitted_cost(tuple(float(w) for w in weights), bool(smooth), mode)
    return (lambda th: vg(th, problem, keys)), (lambda th: v(th, problem, keys))


def tune_intake(settings: IntakeTuneSettings | None = None, *, problem=None,
                progress: bool | None = None) -> TuneResult:
    """Tune the intake loop's settings by clipped Adam on the closed-loop cost.

    **Arguments:** `settings` an :class:`IntakeTuneSettings` (default: 1200 rpm, for the
    level-one plant, tuned on the level-two stand-in); `problem` an
    :class:`IntakeProblem` in place of :func:`intake_problem`'s; `progress` the progress
    line (``None``: :class:`epvajax.Progress`'s rule).

    With ``settings.slope_rounds`` > 0 the step transfer's prior mean ``slope_mean`` is
    first calibrated on the tuning plant (:func:`~epvajax.tune.calibrate_slope_mean`, the
    tuning seeds) and Adam starts there; with ``iters`` 0 no gradient is taken (the hard
    costs come from the calibration's own runs: one compiled program, the hard loop). Where
    the hand settings have no step transfer (``slope_memory`` 0: the level-one plant at
    5000 rpm) the calibration turns it on at ``SLOPE_MEMORY`` cycles, and ``slope_memory``
    joins the result's values (hand value 0); the hard cost before is then the hand
    settings' own run.

    **Returns:** a :class:`TuneResult`: the best point of the run (smoothed cost), the hard
    cost before and after on the same tuning seeds; the hand settings if the tuned ones
    are worse on the hard loop.
    """
    ts = IntakeTuneSettings() if settings is None else settings
    if problem is None:
        problem = intake_problem(ts, adjoint="forward" if ts.iters > 0 else None)
    keys, names, t0 = seed_keys(ts.seed_list), ts.free_names, time.perf_counter()
    start, calib, cost_before, added = problem, None, None, ()
    if ts.slope_rounds:
        problem, base = _slope_problems(problem)
        mean, calib = calibrate_slope_mean(base, keys, rounds=ts.slope_rounds,
                                           weights=ts.weights)
        if base is problem:  # round 1 runs the hand settings
            cost_before = calib[0]["hard_cost"]
        else:  # the hand settings have no step transfer: their own run
            cost_before = _hard_cost(problem.settings, problem, keys, ts.weights)
        start = eqx.tree_at(lambda p: p.settings.slope_mean, base, jnp.float64(mean))
        added = tuple(k for k in ("slope_mean", "slope_memory") if k not in names and (
            k == "slope_mean" or base is not problem))
    theta0 = to_unconstrained(start.settings, names)
    if ts.iters > 0:
        vg, _ = make_cost(start, keys, ts.weights, smooth=True)
        res = optimize(vg, theta0, iters=ts.iters, learning_rate=ts.learning_rate,
                       clip=ts.clip, desc="tune intake", progress=progress)
        _, hard = make_cost(start, keys, ts.weights, smooth=False)
        if cost_before is None:
            cost_before = float(hard(to_unconstrained(problem.settings, names)))
        best, cost_after = res.best, float(hard(res.best))
        history, wall, compile_s = res.history, res.wall_s, res.compile_s
    else:
        best, cost_after = theta0, None
        history, wall, compile_s = np.zeros(0), np.zeros(0), 0.0
        if calib is not None:
            cost_after = _hard_cost(from_unconstrained(theta0, start.settings, smooth=False),
                                    start, keys, ts.weights)
            calib.append(dict(prior=float(start.settings.slope_mean), hard_cost=cost_after))
        else:  # nothing to tune: the hand settings' hard cost
            cost_before = cost_after = _hard_cost(problem.settings, problem, keys, ts.weights)
    keep = cost_after <= cost_before and (ts.iters > 0 or calib is not None)  # else hand
    tuned = from_unconstrained(best if keep else to_unconstrained(problem.settings, names),
                               (start if keep else problem).settings, smooth=False)
    out_names = names + added
    values = {k: float(getattr(tuned, k)) for k in out_names}
    hand = {k: float(getattr(problem.settings, k)) for k in out_names}
    if not keep:
        values = dict(hand)
    tuned_for = _tuned_for(ts, problem, names, hand, calib, history, wall, compile_s,
                           (cost_before, min(cost_after, cost_before), keep), t0)
    return TuneResult(valve="intake", rpm=float(ts.rpm), plant=ts.plant,
                      settings=tuned if keep else problem.settings, values=values, hand=hand,
                      history=history, wall_s=wall, compile_s=compile_s,
                      cost_before=cost_before, cost_after=min(cost_after, cost_before),
                      tuned_for=tuned_for)


def _slope_problems(problem):
    """The calibration's two problems: ``problem`` with ``slope_mean`` and ``slope_memory``
    as arrays (one compiled program for the hand settings and every round), and the one the
    rounds run, with the step transfer on (memory ``SLOPE_MEMORY`` cycles, the hand value
    with holding) where the hand settings have it off (without holding, 5000 rpm:
    :func:`~epvajax.intake.level_one_settings`): ``slope_mean`` acts only through it."""
    s = problem.settings
    problem = eqx.tree_at(lambda p: (p.settings.slope_mean, p.settings.slope_memory), problem,
                          (jnp.float64(s.slope_mean), jnp.float64(s.slope_memory)))
    if float(s.slope_memory) > 0:
        return problem, problem
    return problem, eqx.tree_at(lambda p: p.settings.slope_memory, problem,
                                jnp.float64(SLOPE_MEMORY))


def _tuned_for(ts, problem, names, hand, calib, history, wall, compile_s, costs, t0) -> dict:
    """The gains file's ``tuned_for`` record of :func:`tune_intake`."""
    return dict(
        references_mm=list(ts.references_mm), cycles_per_step=problem.per, runs=ts.runs,
        cycles=problem.n_cycles, seeds=list(ts.seed_list),
        weights=dict(steady=ts.weights[0], first_cycle=ts.weights[1], effort=ts.weights[2]),
        iterations=ts.iters, learning_rate=ts.learning_rate, tune_plant=ts.tune_plant,
        open_cycles=problem.n_cycles - len(ts.references_mm) * problem.per, free=list(names),
        slope_rounds=ts.slope_rounds, slope_calibration=calib, cost_before=costs[0],
        cost_after=costs[1], kept_tuned=costs[2],
        smoothed_cost_history=[float(c) for c in history],
        wall_s=time.perf_counter() - t0, iteration_wall_s=[float(w) for w in wall],
        compile_s=compile_s, hand=hand)


def _hard_cost(settings, problem, keys, weights) -> float:
    """The hard loop's cost at ``settings`` (the calibration's compiled rollout)."""
    return hard_cost(jax.device_get(hard_records(problem, settings, keys)), problem, weights)


def evaluate_intake(problem, settings, seeds):
    """The hard loop at ``settings`` on evaluation ``seeds`` (each >= 10000, else
    :class:`~epvajax.EpvaError`), the seeds vmapped in one call.

    `problem` an :class:`IntakeProblem`, or a list of problems of the same shapes (e.g. the
    same case on scaled plants: one compiled program, the plants vmapped in one call).

    **Returns:** a dict (mm; a list of dicts for a list of problems): ``first_errors``
    ``(seeds, changes)`` the first closed-loop cycle's error after each reference change;
    ``max_abs_steady`` per seed the largest steady error (second half of every step);
    ``three_sigma_9mm`` 3 sigma of the steady peaks at the 9 mm steps (the second half of
    each), deviations about each step's own mean pooled over steps and runs (one degree of
    freedom per step's mean); ``n_three_sigma`` the peaks it pools; ``switched``; the
    cost's terms.
    """
    seeds = evaluation_seeds(seeds)
    keys = seed_keys(seeds)
    s = settings if not settings.smooth else from_unconstrained({}, settings, smooth=False)
    if isinstance(problem, IntakeProblem):
        return _eval_summary(problem, jax.device_get(hard_records(problem, s, keys)), seeds)
    problems = list(problem)
    rec = jax.device_get(hard_records_plants(stack_problems(problems), s, keys))
    return [_eval_summary(p, {k: v[i] for k, v in rec.items()}, seeds)
            for i, p in enumerate(problems)]


def _eval_summary(problem, rec, seeds) -> dict:
    """The figures of :func:`evaluate_intake` from one problem's records."""
    per, lifts = problem.per, np.asarray(problem.schedule.lift) / MM
    n_steps = lifts.size
    closed = np.asarray(rec["closed"]).astype(bool)
    err = (np.asarray(rec["reference"]) - np.asarray(rec["peak"])) / MM
    first, steady, dev9, groups9 = [], [], [], 0
    for r in range(closed.shape[0]):
        cl = np.where(closed[r])[0]
        row, ss = [], []
        for i in range(n_steps):
            idx = cl[i * per:(i + 1) * per]
            if i >= 1:
                row.append(float(err[r, idx[0]]) if idx.size else np.nan)
            tail = idx[per // 2:]
            if tail.size:
                ss.append(np.max(np.abs(err[r, tail])))
                if abs(lifts[i] - 9.0) < 1e-9:
                    pk = np.asarray(rec["peak"])[r, tail] / MM
                    dev9.extend(pk - pk.mean())
                    groups9 += 1
        first.append(row)
        steady.append(float(np.max(ss)) if ss else np.nan)
    dev9 = np.asarray(dev9)
    terms = cost_terms({k: jnp.asarray(v) for k, v in rec.items()}, per, n_steps)
    return dict(first_errors=np.asarray(first), max_abs_steady=np.asarray(steady),
                three_sigma_9mm=(float(3 * np.sqrt(np.sum(dev9**2) / (dev9.size - groups9)))
                                 if dev9.size > groups9 else np.nan),
                n_three_sigma=int(dev9.size),
                switched=closed.any(axis=1), seeds=list(seeds),
                terms={k: float(v) for k, v in terms._asdict().items()})

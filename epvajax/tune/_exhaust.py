"""Gradient tuning of the exhaust loop (Secs. 4.3-4.5, 5.4): its tunable settings as an
explicit dict of unconstrained floats, a batch-averaged closed-loop cost, clipped Adam on
its forward-mode gradient, and the hard loop judged on evaluation seeds.

The thesis tuned the exhaust loop's PI and estimator by hand (L1513, L1829-L1831). Here
the tunables (:data:`EXHAUST_TUNABLE`) are

- the per-cycle PI: ``kp``, ``ki`` and the anti-windup clamp ``trim_max`` (log);
- the Kalman estimator's process-noise densities ``kf_qx``, ``kf_qv`` (log; the sensor's
  density is fixed at its true value: the steady Kalman gain depends only on the ratio);
- the feedforward's set-point correction ``ff_offset`` (mm) and ``ff_slope`` (-, in units
  of 0.1): the threshold the PDC fires at (or the lift the lag table is read at) is
  ``r + ff_offset + ff_slope (r - 8 mm)`` (:meth:`epvajax.exhaust.ExhaustSettings.ff_setpoint`).

The cost runs the smooth loop (:attr:`epvajax.exhaust.ExhaustConfig.smooth`: the firing
time interpolated within the sample, the pulse and command fractions of a sample) and is
differentiated in forward mode (``jax.jvp`` per tunable, as ``jax.jacfwd``): the PDC's
early-exit ``while_loop`` and diffrax's forward-mode solves have no reverse-mode rule, and
with seven tunables forward mode costs about as much as one reverse pass would.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .._errors import EpvaError
from .._params import default_params
from ..exhaust import (
    SETTINGS_INFO,
    default_settings,
    draw_chamber_drop,
    draw_p_evo,
    make_config,
    nominal_chamber_mass,
    replace_settings,
    run,
    run_with_draws,
    summarize,
    with_settings,
    with_table,
)
from ..units import MM, MS
from ._optimize import optimize
from ._result import TuneResult
from ._seeds import evaluation_seeds, tuning_seeds

#: The exhaust loop's tunable settings (names of :class:`epvajax.exhaust.ExhaustSettings`).
EXHAUST_TUNABLE = ("kp", "ki", "trim_max", "kf_qx", "kf_qv", "ff_offset", "ff_slope")
#: Tunables optimised as their logarithm (positive settings).
_LOG = ("kp", "ki", "trim_max", "kf_qx", "kf_qv")
#: The others: optimised as value / scale (scale in SI: mm for the offset).
_LINEAR_SCALE = {"ff_offset": MM, "ff_slope": 0.1}
#: The reference sequences (mm): the blowdown case of Sec. 4.4 and the chamber of Sec. 5.4.
EXHAUST_CASES = {"blowdown": (11.0, 6.0, 8.0, 11.0), "chamber": (8.0, 6.0, 10.0, 8.0)}


@dataclasses.dataclass(frozen=True)
class ExhaustTuneSettings:
    """What :func:`tune_exhaust` tunes, on what, and how (hashable).

    **Fields:** `cases` the back-pressure cases (:data:`EXHAUST_CASES`), their costs
    averaged; `plant` the tuning plant (``"level_two"``); `feedforward` ``"predictive"``
    or ``"table"``; `rpm`, `supply_psi` (psi gauge), `noise_mm` the sensor's sigma;
    `cycles_per_step` cycles at each reference of a tuning run; `seeds` the tuning draws
    (each < 10000); `tunable` the names tuned (of :data:`EXHAUST_TUNABLE`); the weights
    `w_steady` (mm^-2), `w_first` (mm^-2), `w_effort` (ms^-2); `iters`, `learning_rate`
    (in the unconstrained space), `clip` (global gradient norm) of the optimiser;
    `window_only` the tuning stand-in: only each cycle's 16 ms window simulated, the
    chamber back at its recovered pressure every cycle (``chamber_recovered``; the
    blowdown case is exactly the full-cycle loop, its cycles being independent).
    """

    cases: tuple = ("blowdown", "chamber")
    plant: str = "level_two"
    feedforward: str = "predictive"
    rpm: float = 600.0
    supply_psi: float = 120.0
    noise_mm: float = 0.1
    cycles_per_step: int = 4
    seeds: tuple = tuple(range(8))
    tunable: tuple = EXHAUST_TUNABLE
    w_steady: float = 1.0
    w_first: float = 1.0
    w_effort: float = 0.01
    iters: int = 30
    learning_rate: float = 0.05
    clip: float = 1.0
    window_only: bool = True

    def check(self):
        """Raise :class:`EpvaError` (one line) on a bad field."""
        for c in self.cases:
            if c not in EXHAUST_CASES:
                raise EpvaError(f"tune exhaust: case {c!r} unknown; valid: blowdown, chamber")
        if not self.cases:
            raise EpvaError("tune exhaust: at least one case is needed")
        for n in self.tunable:
            if n not in EXHAUST_TUNABLE:
                raise EpvaError(f"tune exhaust: {n!r} is not tunable; valid: "
                                f"{', '.join(EXHAUST_TUNABLE)}")  # fmt: skip
        if int(self.cycles_per_step) < 2:
            raise EpvaError("tune exhaust: cycles_per_step must be >= 2 (a steady cycle)")
        tuning_seeds(self.seeds, "tune exhaust")
        return self


# --- the tunables as unconstrained floats ------------------------------------------------


def exhaust_to_unconstrained(settings, names=EXHAUST_TUNABLE) -> dict:
    """``{name: float}`` of the exhaust settings ``settings`` in the tuning space: log of
    the positive ones, value / scale of ``ff_offset`` (mm) and ``ff_slope`` (0.1)."""
    out = {}
    for n in names:
        v = getattr(settings, n)
        out[n] = jnp.log(v) if n in _LOG else v / _LINEAR_SCALE[n]
    return {k: jnp.asarray(v, jnp.float64) for k, v in out.items()}


def exhaust_from_unconstrained(theta: dict, settings):
    """The exhaust settings ``settings`` with the tunables of ``theta`` put in (traceable)."""
    vals = {n: jnp.exp(v) if n in _LOG else v * _LINEAR_SCALE[n] for n, v in theta.items()}
    return replace_settings(settings, **vals) if vals else settings


# --- the problem: configurations, references, random inputs -----------------------------


class _Case(NamedTuple):
    cfg: object  # ExhaustConfig (hand settings)
    refs: jnp.ndarray  # (n,) m
    first: np.ndarray  # (n,) bool: first cycle after a reference change
    steady: np.ndarray  # (n,) bool: second half of a step
    within: np.ndarray  # (n,) bool: not the first cycle of a step (lag change counted)


def _masks(n_steps, per):
    k = np.arange(n_steps * per) % per
    first = (k == 0) & (np.arange(n_steps * per) >= per)
    return first, (k >= per // 2) & (k > 0), k > 0


def _settings_for(ts: ExhaustTuneSettings, base=None):
    s = default_settings() if base is None else base
    return replace_settings(s, noise=float(ts.noise_mm) * MM)


@functools.lru_cache(maxsize=16)
def _config(case, plant, feedforward, rpm, supply_psi, noise_mm, window_only, smooth):
    """The configuration of one case (cached: the model fit takes seconds)."""
    s = replace_settings(default_settings(), noise=float(noise_mm) * MM)
    cfg = make_config(default_params("exhaust"), s, rpm=rpm, supply_psi=supply_psi,
                      kind=case, plant=plant)  # fmt: skip
    if feedforward == "table":
        cfg = with_table(cfg)
    return dataclasses.replace(cfg, smooth=smooth,
                               full_cycle=cfg.full_cycle and not window_only,
                               chamber_recovered=window_only and case == "chamber")  # fmt: skip


def exhaust_case(ts: ExhaustTuneSettings, case: str, *, smooth=True, plant=None,
                 cycles_per_step=None, window_only=None) -> _Case:  # fmt: skip
    """The configuration, references and cost masks of ``case`` under ``ts`` (``plant``,
    ``cycles_per_step``, ``window_only`` override ``ts``'s)."""
    plant = ts.plant if plant is None else plant
    per = int(ts.cycles_per_step if cycles_per_step is None else cycles_per_step)
    wo = ts.window_only if window_only is None else window_only
    cfg = _config(case, plant, ts.feedforward, float(ts.rpm), float(ts.supply_psi),
                  float(ts.noise_mm), bool(wo), bool(smooth))  # fmt: skip
    refs_mm = EXHAUST_CASES[case]
    refs = jnp.asarray(np.repeat(np.asarray(refs_mm) * MM, per))
    first, steady, within = _masks(len(refs_mm), per)
    return _Case(cfg=cfg, refs=refs, first=first, steady=steady, within=within)


def draws_for(cfg, n, seeds):
    """The random inputs of each seed, as :func:`epvajax.exhaust.run` draws them:
    ``(draws (runs, n), noise (runs, n, n_window))``."""
    s = cfg.settings

    def one(seed):
        k1, k2 = jax.random.split(jax.random.PRNGKey(int(seed)))
        d = draw_p_evo(k1, n, s) if cfg.kind == "blowdown" else draw_chamber_drop(k1, n, s)
        return d, s.noise * jax.random.normal(k2, (n, cfg.n_window), dtype=jnp.float64)

    ds, ns = zip(*[one(k) for k in seeds])
    return jnp.stack(ds), jnp.stack(ns)


# --- the cost ----------------------------------------------------------------------------


class ExhaustCostTerms(NamedTuple):
    """The cost's terms, averaged over the batch: mean squared steady error (mm^2), mean
    squared first-cycle error after each reference change (mm^2), mean squared
    cycle-to-cycle change of the solenoid-2 lag within a step (ms^2)."""

    steady: jnp.ndarray
    first: jnp.ndarray
    effort: jnp.ndarray


def _masked_mean(x, mask):
    w = jnp.broadcast_to(jnp.asarray(mask, x.dtype), x.shape)
    return jnp.sum(jnp.where(w > 0, x, 0.0)) / jnp.sum(w)


def _terms(out, refs, masks) -> ExhaustCostTerms:
    first, steady, within = masks
    err = (out.peak - refs[None, :]) / MM  # (runs, n)
    dlag = jnp.diff(out.lag, axis=1) / MS
    dlag = jnp.where(jnp.isfinite(dlag), dlag, 0.0)
    return ExhaustCostTerms(steady=_masked_mean(err**2, steady),
                            first=_masked_mean(err**2, first),
                            effort=_masked_mean(dlag**2, within[1:]))  # fmt: skip


def _run_batch(cfg, refs, draws, noise):
    m0 = nominal_chamber_mass(cfg)
    lags = jnp.full(refs.shape, cfg.settings.lag_max)
    return jax.vmap(lambda d, z: run_with_draws(cfg, refs, d, z, lags, m0))(draws, noise)


def _case_terms_raw(theta, cfg, refs, draws, noise, masks):
    s = exhaust_from_unconstrained(theta, cfg.settings)
    return _terms(_run_batch(with_settings(cfg, s), refs, draws, noise), refs, masks)


_case_terms = eqx.filter_jit(_case_terms_raw)


def _weighted(t: ExhaustCostTerms, ts: ExhaustTuneSettings):
    return ts.w_steady * t.steady + ts.w_first * t.first + ts.w_effort * t.effort


def exhaust_cost(params: dict, settings: ExhaustTuneSettings, seeds, *, smooth=True,
                 evaluation=False, terms=False):  # fmt: skip
    """The batch-averaged closed-loop cost of the exhaust loop.

    $$J = w_s \\overline{e_{ss}^2} + w_f \\overline{e_{1}^2} + w_u \\overline{\\Delta\\tau^2}$$

    averaged over the cases of ``settings`` and the runs of ``seeds``: e_ss the peak-lift
    error (mm) over the second half of each step, e_1 that of the first closed-loop cycle
    after each reference change, Delta tau the change of the solenoid-2 lag (ms) from
    cycle to cycle within a step (the solenoid effort).

    **Arguments:** `params` ``{name: float}`` in the tuning space (:func:`exhaust_to_unconstrained`;
    the hand settings for the names left out); `settings` an :class:`ExhaustTuneSettings`;
    `seeds` the disturbance draws (< 10000, or >= 10000 with `evaluation`); `smooth` the
    smooth loop (else the real-time one); `terms` also return the per-case
    :class:`ExhaustCostTerms`.

    **Returns:** the cost (a JAX scalar; traceable in `params`), or ``(cost, terms)``.
    """
    seeds = (evaluation_seeds if evaluation else tuning_seeds)(seeds, "exhaust cost")
    total, per_case = 0.0, {}
    for case in settings.cases:
        c = exhaust_case(settings, case, smooth=smooth)
        draws, noise = draws_for(c.cfg, c.refs.shape[0], seeds)
        t = _case_terms(params, c.cfg, c.refs, draws, noise, (c.first, c.steady, c.within))
        per_case[case] = t
        total = total + _weighted(t, settings) / len(settings.cases)
    return (total, per_case) if terms else total


def exhaust_value_and_grad(settings: ExhaustTuneSettings, seeds, *, smooth=True):
    """``theta -> (cost, gradient)`` of :func:`exhaust_cost` on the batch ``seeds``, the
    gradient by forward mode (one tangent per tunable, :func:`jax.jacfwd`'s way), the
    random inputs drawn once (common random numbers)."""
    seeds = tuning_seeds(seeds, "exhaust cost")
    parts = []
    for case in settings.cases:
        c = exhaust_case(settings, case, smooth=smooth)
        draws, noise = draws_for(c.cfg, c.refs.shape[0], seeds)
        parts.append((c.cfg, c.refs, draws, noise, (c.first, c.steady, c.within)))

    @eqx.filter_jit
    def vg_case(theta, cfg, refs, draws, noise, masks):
        flat, unravel = ravel_pytree(theta)

        def f(x):
            return _weighted(_case_terms_raw(unravel(x), cfg, refs, draws, noise, masks),
                             settings)  # fmt: skip

        val, tan = jax.vmap(lambda v: jax.jvp(f, (flat,), (v,)))(jnp.eye(flat.size))
        return val[0], unravel(tan)

    def vg(theta):
        tot, grad = 0.0, jax.tree_util.tree_map(jnp.zeros_like, theta)
        for p in parts:
            v, g = vg_case(theta, *p)
            tot = tot + v / len(parts)
            grad = jax.tree_util.tree_map(lambda a, b: a + b / len(parts), grad, g)
        return tot, grad

    return vg


# --- tuning ------------------------------------------------------------------------------


def tune_exhaust(settings: ExhaustTuneSettings | None = None, *,
                 progress: bool | None = None) -> TuneResult:  # fmt: skip
    """Tune the exhaust loop's settings by clipped Adam on :func:`exhaust_cost`.

    From the hand settings (:func:`epvajax.exhaust.default_settings`), ``settings.iters``
    steps on the smoothed cost over the tuning seeds; the best point is kept only if the
    real-time (hard) loop's cost on the same seeds is not worse than the hand settings'
    (else the hand settings are returned).

    **Returns:** a :class:`~epvajax.tune.TuneResult` (``.write(path)`` the gains file).
    """
    ts = (ExhaustTuneSettings() if settings is None else settings).check()
    hand_s = _settings_for(ts)
    theta0 = exhaust_to_unconstrained(hand_s, ts.tunable)
    vg = exhaust_value_and_grad(ts, ts.seeds)
    t0 = time.perf_counter()
    res = optimize(vg, theta0, iters=ts.iters, learning_rate=ts.learning_rate, clip=ts.clip,
                   desc="tune exhaust", progress=progress)  # fmt: skip
    cost_before = float(exhaust_cost(theta0, ts, ts.seeds, smooth=False))
    cost_after = float(exhaust_cost(res.best, ts, ts.seeds, smooth=False))
    smoothed_best = exhaust_from_unconstrained(res.best, hand_s)
    best = res.best if cost_after <= cost_before else theta0
    tuned = exhaust_from_unconstrained(best, hand_s)
    values = {k: float(getattr(tuned, k)) for k in ts.tunable}
    hand = {k: float(getattr(hand_s, k)) for k in ts.tunable}
    tuned_for = dict(
        cases={c: list(EXHAUST_CASES[c]) for c in ts.cases}, feedforward=ts.feedforward,
        supply_psi=float(ts.supply_psi), noise_mm=float(ts.noise_mm),
        cycles_per_step=int(ts.cycles_per_step), runs=len(ts.seeds), seeds=list(ts.seeds),
        weights=dict(steady=ts.w_steady, first_cycle=ts.w_first, effort=ts.w_effort),
        iterations=ts.iters, learning_rate=ts.learning_rate, tune_plant=ts.plant,
        window_only=ts.window_only, cost_before=cost_before,
        cost_after=min(cost_after, cost_before),
        smoothed_cost_history=[float(c) for c in res.history],
        wall_s=time.perf_counter() - t0, hand=hand,
        smoothed_best={k: float(getattr(smoothed_best, k)) for k in ts.tunable},
        hard_cost_at_smoothed_best=cost_after,
    )  # fmt: skip
    return TuneResult(valve="exhaust", rpm=float(ts.rpm), plant=ts.plant, settings=tuned,
                      values=values, hand=hand, history=res.history, wall_s=res.wall_s,
                      compile_s=res.compile_s, cost_before=cost_before,
                      cost_after=min(cost_after, cost_before), tuned_for=tuned_for)


# --- evaluation --------------------------------------------------------------------------


def exhaust_settings_with(values: dict, base=None, *, source="gains"):
    """The exhaust settings ``base`` (default :func:`epvajax.exhaust.default_settings`)
    with ``values`` ``{name: SI float}`` put in; an unknown name is one-line
    :class:`EpvaError` naming ``source``."""
    for k, v in values.items():
        if k not in SETTINGS_INFO:
            raise EpvaError(f"{source}: unknown exhaust setting {k!r}")
        if not math.isfinite(float(v)):
            raise EpvaError(f"{source}: exhaust setting {k!r} must be finite, got {v!r}")
    base = default_settings() if base is None else base
    return replace_settings(base, **{k: float(v) for k, v in values.items()}) if values else base


def evaluate_exhaust(values: dict, settings: ExhaustTuneSettings, seeds, *, case: str,
                     plant=None, cycles_per_step=None, feedforward=None) -> dict:  # fmt: skip
    """The real-time (hard, full-cycle) loop at the settings ``values`` (``{name: SI}``,
    the hand settings for the rest; ``{}``: the hand settings) on evaluation ``seeds``
    (each >= 10000, else :class:`EpvaError`).

    **Returns:** a dict (mm): ``first_errors`` ``(runs, changes)`` the first closed-loop
    cycle's |error| after each reference change, ``steady_max`` per run the largest
    |error| over the second half of every step, ``steady_rms`` per run, ``solver_failures``.
    """
    seeds = evaluation_seeds(seeds, "evaluate exhaust")
    ff = settings.feedforward if feedforward is None else feedforward
    ts = dataclasses.replace(settings, feedforward=ff)
    c = exhaust_case(ts, case, smooth=False, plant=plant, cycles_per_step=cycles_per_step,
                     window_only=False)  # fmt: skip
    cfg = with_settings(c.cfg, exhaust_settings_with(values, c.cfg.settings))
    per = int(ts.cycles_per_step if cycles_per_step is None else cycles_per_step)
    steps = [per] * len(EXHAUST_CASES[case])
    first, smax, srms, fails = [], [], [], 0
    for seed in seeds:
        out = jax.device_get(run(cfg, c.refs, jax.random.PRNGKey(seed)))
        r = summarize(out, steps)["summary"]
        first.append([p["first_cycle_error_mm"] for p in r["steps"][1:]])
        err = np.abs(np.asarray(out.peak) - np.asarray(c.refs)) / MM
        smax.append(float(np.max(err[c.steady])))
        srms.append(float(np.sqrt(np.mean(err[c.steady] ** 2))))
        fails += r["solver_failures"]
    return dict(first_errors=np.asarray(first), steady_max=np.asarray(smax),
                steady_rms=np.asarray(srms), solver_failures=fails, seeds=list(seeds),
                references_mm=list(EXHAUST_CASES[case]), cycles_per_step=per)  # fmt: skip

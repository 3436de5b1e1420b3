"""A fitting problem: bench recordings as batched experiments, and their residuals.

Every cycle of every recording is its own experiment: it runs one solenoid period of the
level-one model from its own initial state, at its own drive (the supply pressure of that
cycle where the recording has a supply channel, else the stated one), and its samples are
compared with the measured lift. Cycles of the same sample period form a *group* (of
any periods), simulated as the lanes of one batched solve (:func:`epvajax.level_one.solve_batch`, as
:func:`epvajax.level_one.simulate_batch` runs it; ``group_lift_raw``).

Initial state of a cycle (``warmup``): ``"recording"`` (default) starts cycle ``k`` of a
recording (its index in the recording, from 0) from the state the nominal drive reaches
from rest in ``min(k + lead_periods, WARMUP_PERIODS)`` periods: a continuously running
bench, whose chamber and outlet-valve gas is not back at rest after a period (see
docs/FITTING.md), recorded after ``lead_periods`` unrecorded periods (1 for ``epvajax
synth`` and the shipped data); ``"cycle"`` does that warm-up per cycle at the cycle's own
drive; ``"rest"`` starts every cycle from ``rest_state``. The preceding cycles' own supply
ripple and jitter are not replayed: measured, their memory is below the ODE solve's noise
(``WARMUP_PERIODS``).

Nuisance parameters (per recording): ``offset`` (lift sensor offset, m, added to the model
lift) and ``supply`` (a correction of the supply pressure, Pa, added to every cycle's
supply). They describe the data, not the actuator.
"""

from __future__ import annotations

import dataclasses
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from epvajax import Drive, EpvaError
from epvajax.bench import Recording
from epvajax.level_one import (
    ATOL,
    LIFT_INDEX,
    RTOL,
    broadcast_params,
    rest_state,
    simulate_cycle,
    solve_batch,
    step_budget,
)
from epvajax.units import MM, PSI

from ._bijectors import Interval

NUISANCE_KINDS = ("offset", "supply")
#: Per-cycle nuisances (solenoid delay jitter): ``shift`` delays the cycle's whole response
#: (solenoid 1's delay), ``lag`` corrects solenoid 2's lag within the cycle (the second
#: solenoid's delay relative to the first). The ``shift`` columns of the Jacobian are
#: forward-mode; the ``lag`` columns central differences (``LAG_FD_STEP``) by default,
#: forward-mode through the batched solver's switching-time derivatives on request
#: (``FitModel(lag_fd=False)``; measured slower and, at the fit's tolerances, less accurate:
#: docs/FITTING.md).
CYCLE_NUISANCE_KINDS = ("shift", "lag")
#: Bijectors of the per-cycle nuisances (optimiser space -> s): ``shift`` bounded to
#: +-1 ms, ``lag`` to +-0.5 ms (20 and 7 standard deviations of the shipped jitter, 0.05 ms
#: per solenoid; delays that large would be a mis-split cycle, not jitter; and 0.5 ms keeps
#: the lag inside the on-time at the bench points, lag 5 ms of 6 ms). Without a bound
#: nothing keeps an early, lightly damped LM step from sliding a cycle's response by
#: whole milliseconds where the residual surface is flat, and a weakly identified lag (at
#: 24 ms the closing moves 38 um per 0.1 ms of lag, about 2.5 noise sigmas) wanders.
CYCLE_NUISANCE_BIJECTOR = {"shift": Interval(-1e-3, 1e-3), "lag": Interval(-0.5e-3, 0.5e-3)}
#: Central-difference step of the ``lag`` columns in optimiser units (0.04 at u = 0 is
#: 10 us of lag: a quarter of a sample, far above the ODE solve's noise, far below the
#: millisecond scale on which the response bends).
LAG_FD_STEP = 0.04
#: Optimiser units of the nuisance parameters: offset in mm, supply correction in psi.
NUISANCE_SCALE = {"offset": MM, "supply": PSI}
WARMUPS = ("recording", "cycle", "rest")
#: Most warm-up periods from rest before a fitted cycle: after 3 the state is periodic to
#: within the ODE solve's noise (the outlet-valve control-volume air mass ``m_l`` comes
#: closer to its periodic value by a factor ~24 per period; the next cycle's lift is then
#: within 0.1 um). One period alone leaves 1-4 um of systematic error in every cycle but a
#: recording's first, enough to bias a fit (docs/FITTING.md, "Initial state"). The
#: nominal drive is used: replaying each preceding cycle's own ripple and jitter changes
#: the residual at the truth by no more than the solve's noise.
WARMUP_PERIODS = 3


class Group(eqx.Module):
    """Cycles at one sample period ``dt`` (leading axis: cycles), of any lengths up to
    ``n`` samples (each cycle's own period, ``n_cycle``; masked past it). One group is one
    batched solve: recordings of different periods share it (their lanes end at their own
    periods), so the compiled fit holds one copy of the solve per sample period, not one
    per cycle length (docs/FITTING.md, compile time)."""

    meas: jnp.ndarray  # (C, n) measured lift, m (0 where masked)
    mask: jnp.ndarray  # (C, n) bool: sample exists
    drive: Drive  # leaves (C,): each cycle's drive
    rec: jnp.ndarray  # (C,) int: recording index of each cycle
    warm_drive: Drive  # leaves (W,): the nominal drive of each recording in the group
    warm_rec: jnp.ndarray  # (W,) int: the recording of each warm-up lane
    warm_lane: jnp.ndarray  # (C,) int: each cycle's warm-up lane
    warm_periods: jnp.ndarray  # (C,) int: warm-up periods from rest before each cycle
    n_cycle: jnp.ndarray  # (C,) int: samples of each cycle's own period (<= n)
    n: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    n_warm: int = eqx.field(static=True, default=1)  # max(warm_periods)


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which cycles of a recording enter the fit (indices into the recording's cycles)."""

    label: str
    recording: Recording
    cycles: tuple[int, ...]


def label_of(rec: Recording, k: int) -> str:
    base = os.path.basename(rec.source)
    for ext in (".csv.gz", ".csv"):
        if base.endswith(ext):
            base = base[: -len(ext)]
    return base or f"recording{k}"


def select_cycles(rec: Recording, max_cycles: int | None, label: str) -> Selection:
    """Up to ``max_cycles`` complete cycles, evenly spaced over the recording."""
    n_per = int(np.floor(rec.op.period_ms * 1e-3 / rec.dt + 1e-6))
    slices = rec.cycle_slices()
    complete = [k for k, s in enumerate(slices) if s.stop - s.start >= n_per - 1]
    if not complete:
        raise EpvaError(f"{rec.source}: no complete cycle to fit")
    if max_cycles is not None and len(complete) > max_cycles:
        pick = np.unique(np.round(np.linspace(0, len(complete) - 1, max_cycles)).astype(int))
        complete = [complete[i] for i in pick]
    return Selection(label, rec, tuple(complete))


def build_groups(selections: list[Selection], lead_periods: int = 1) -> tuple[Group, ...]:
    """Batch the selected cycles of all recordings into groups, one per sample period.

    ``lead_periods``: unrecorded periods the valve ran (from rest, at the nominal drive)
    before each recording's first cycle; cycle ``k`` is warmed up over
    ``min(k + lead_periods, WARMUP_PERIODS)`` periods.
    """
    if isinstance(lead_periods, bool) or not isinstance(lead_periods, int | np.integer) \
            or lead_periods < 0:
        raise EpvaError(f"lead_periods must be a whole number >= 0, got {lead_periods!r}")
    buckets: dict = {}
    for r, sel in enumerate(selections):
        rec = sel.recording
        dt = round(rec.dt, 12)
        n = int(np.floor(rec.op.period_ms * 1e-3 / dt + 1e-6))
        nominal = rec.op.drive()
        slices = rec.cycle_slices()
        for k in sel.cycles:
            s = slices[k]
            seg = rec.lift[s][:n]
            meas = np.zeros(n)
            mask = np.zeros(n, dtype=bool)
            meas[: seg.size] = seg
            mask[: seg.size] = True
            supply = (float(np.mean(rec.supply[s])) if rec.supply is not None
                      else float(nominal.supply))
            oil = float(np.mean(rec.oil[s])) if rec.oil is not None else float(nominal.oil)
            drive = (supply, oil, float(nominal.period), float(nominal.on_time), float(nominal.lag))
            warm = tuple(float(getattr(nominal, f)) for f in Drive.__dataclass_fields__)
            periods = min(k + int(lead_periods), WARMUP_PERIODS)
            buckets.setdefault(dt, []).append((meas, mask, drive, r, warm, periods, n))
    groups = []
    for dt, items in buckets.items():
        meas, mask, drive, rec, warm, periods, n_cyc = zip(*items)
        n = max(n_cyc)
        meas = [np.pad(x, (0, n - x.size)) for x in meas]
        mask = [np.pad(x, (0, n - x.size)) for x in mask]
        dr = np.asarray(drive)
        # one warm-up lane per recording in the group (its cycles share the nominal drive)
        warm_rec = sorted(set(rec))
        wd = np.asarray([warm[rec.index(r)] for r in warm_rec])
        groups.append(Group(
            meas=jnp.asarray(np.stack(meas)),
            mask=jnp.asarray(np.stack(mask)),
            drive=Drive(*(jnp.asarray(dr[:, j]) for j in range(5))),
            rec=jnp.asarray(np.asarray(rec, dtype=np.int32)),
            warm_drive=Drive(*(jnp.asarray(wd[:, j]) for j in range(5))),
            warm_rec=jnp.asarray(np.asarray(warm_rec, dtype=np.int32)),
            warm_lane=jnp.asarray(np.asarray([warm_rec.index(r) for r in rec], dtype=np.int32)),
            warm_periods=jnp.asarray(np.asarray(periods, dtype=np.int32)),
            n_cycle=jnp.asarray(np.asarray(n_cyc, dtype=np.int32)),
            n=n,
            dt=dt,
            n_warm=int(max(periods)),
        ))
    return tuple(groups)


def _shift_supply(drive: Drive, dp):
    return Drive(drive.supply + dp, drive.oil, drive.period, drive.on_time, drive.lag)


def group_lift(params, group: Group, offsets, supply_dp, warmup: str, adjoint: str,
               shift=None, dlag=None, rtol=None, max_steps=None):
    """Model lift of every cycle of a group, (C, n), m, with the nuisance corrections.

    ``shift`` (C,) s delays each cycle's response (linear interpolation on the sample
    grid, as :func:`epvajax.bench.synthesize` does); ``dlag`` (C,) s is added to solenoid 2's
    lag (as :func:`epvajax.bench.synthesize` realises the second solenoid's jitter).
    """
    n, dt = group.n, group.dt
    c = group.meas.shape[0]
    shift = jnp.zeros(c) if shift is None else shift
    dlag = jnp.zeros(c) if dlag is None else dlag
    grid = jnp.arange(n, dtype=jnp.float64) * dt
    if adjoint == "forward":
        lift, result = group_lift_raw(params, group, supply_dp, warmup, dlag[None], rtol,
                                      max_steps)
        return delay_offset(group, lift[0], shift, offsets), result[0]
    tol = {} if rtol is None else dict(rtol=rtol, atol=rtol)
    if max_steps is not None:
        tol["max_steps"] = int(max_steps)
    drives = _shift_supply(group.drive, supply_dp[group.rec])
    lag = jnp.clip(drives.lag + dlag, 0.0, drives.on_time - dt)  # keep 0 <= lag < on-time
    cyc_drives = Drive(drives.supply, drives.oil, drives.period, drives.on_time, lag)

    def one(drive, cyc_drive, lane, r, sh, periods, n_cyc):  # diffrax per cycle (reverse mode)
        if warmup == "rest":
            y0 = rest_state(params, drive)
        else:
            wd = drive if warmup == "cycle" else jax.tree.map(
                lambda x: x[lane], _shift_supply(group.warm_drive, supply_dp[group.warm_rec]))
            ys = [rest_state(params, wd)]
            for _ in range(group.n_warm):
                ys.append(simulate_cycle(params, wd, ys[-1], n, dt, adjoint=adjoint, **tol)[1])
            y0 = jnp.stack(ys)[periods]
        trace, _ = simulate_cycle(params, cyc_drive, y0, n, dt, adjoint=adjoint, **tol)
        return _delayed(sh, trace.lift, n_cyc, grid) + offsets[r], trace.result

    return jax.vmap(one)(drives, cyc_drives, group.warm_lane, group.rec, shift,
                         group.warm_periods, group.n_cycle)


def _tol(rtol, max_steps):
    tol = dict(rtol=RTOL, atol=ATOL) if rtol is None else dict(rtol=rtol, atol=rtol)
    tol["max_steps"] = step_budget(1, tol["rtol"], tol["atol"]) if max_steps is None \
        else int(max_steps)
    return tol


def group_lift_raw(params, group: Group, supply_dp, warmup: str, dlag, rtol=None,
                   max_steps=None):
    """Model lift of every cycle of a group before the shift and offset, for ``K`` variants
    of the lag correction ``dlag`` (K, C) s at once: ``(lift (K, C, n) m, result (K, C))``
    (``result`` nonzero where a lane's solve, its warm-up included, ran out of steps).

    One batched solve (:func:`epvajax.level_one.solve_batch`, lift saved only) whose lanes
    are the K x C cycle variants, run over ``n_warm + 1`` periods in one ``lax.scan``: lane
    ``c`` starts from rest at period ``n_warm - warm_periods[c]``, runs its warm-up periods
    at the warm-up drive (the recording's nominal drive, or with ``warmup="cycle"`` the
    cycle's own without the lag correction), then its own period. The compiled program
    thus holds a single copy of the solve (and of its forward-mode derivative); a separate
    warm-up solve would be a second one and double the XLA compilation of the fit's
    programs (docs/FITTING.md, compile time). Lanes that have not started yet run from
    rest and are discarded (the solve's cost per step depends little on the lane count).
    """
    n, dt = group.n, group.dt
    c = group.meas.shape[0]
    k = dlag.shape[0]
    tol = _tol(rtol, max_steps)

    def tile(x):
        return jnp.tile(x, (k,) + (1,) * (jnp.ndim(x) - 1))

    drives = _shift_supply(group.drive, supply_dp[group.rec])
    lag = jnp.clip(drives.lag[None, :] + dlag, 0.0, (drives.on_time - dt)[None, :])
    cyc = Drive(tile(drives.supply), tile(drives.oil), tile(drives.period),
                tile(drives.on_time), lag.reshape(-1))
    if warmup == "cycle":
        wd = drives
    else:
        wd = jax.tree.map(lambda x: x[group.warm_lane],
                          _shift_supply(group.warm_drive, supply_dp[group.warm_rec]))
    wd = jax.tree.map(tile, wd)
    y_rest = _tangent_like(jax.vmap(lambda d: rest_state(params, d))(wd), params)
    nw = 0 if warmup == "rest" else group.n_warm
    start = tile(nw - group.warm_periods) if nw else jnp.zeros(k * c, dtype=jnp.int32)
    params_b = broadcast_params(params, k * c)

    def period(carry, s):
        y, res = carry
        y_in = jnp.where((s <= start)[:, None], y_rest, y)
        d = jax.tree.map(lambda a, b: jnp.where(s < nw, a, b), wd, cyc)
        ys, y_end, r, _ = solve_batch(params_b, d, y_in, 1, n, dt, rtol=tol["rtol"],
                                      atol=tol["atol"], max_steps=tol["max_steps"],
                                      save=(LIFT_INDEX,))
        return (y_end, jnp.maximum(res, jnp.where(s >= start, r, 0))), ys[:, :, 0]

    # The lift is a per-period output, not a carry: a carry whose tangent starts as a
    # symbolic zero makes JAX trace the loop's derivative twice (see _tangent_like, which
    # starts the state's carry with an explicit tangent for the same reason).
    init = (y_rest, jnp.zeros(k * c, dtype=jnp.int32))
    (_, res), lifts = jax.lax.scan(period, init, jnp.arange(nw + 1))
    return lifts[-1].reshape(k, c, n), res.reshape(k, c)


@jax.custom_jvp
def _tangent_like(y, like):
    """``y`` unchanged; in forward mode its tangent is ``y``'s own made explicit (zeros where
    ``y`` has none) and batched along ``like``'s tangents.

    Why: the rest state does not depend on the fitted parameters, so the warm-up scan's
    carry would start with a symbolic zero tangent, unbatched; JAX's scan derivative and
    its batching rule then each trace the loop twice to find that the carry's tangent is
    nonzero and batched. Started so, the error-controlled tangent solve is traced twice
    instead of four times (the default fit's Jacobian program: 10.3 -> 5.6 s of tracing,
    docs/RESULTS.md). The values, and the tangents' values, are the same."""
    return y


@_tangent_like.defjvp
def _tangent_like_jvp(primals, tangents):
    y, _ = primals
    ty, t_like = tangents
    leaves = [t for t in jax.tree_util.tree_leaves(t_like)
              if jnp.issubdtype(jnp.result_type(t), jnp.inexact)]
    if not leaves:
        return y, ty
    tag = sum(jnp.sum(t) for t in leaves)  # any batched tangent batches it
    return y, jnp.where(True, ty, tag)  # ty exactly (a select, no arithmetic)


def delay_offset(group: Group, lift, shift, offsets):
    """The raw lift (C, n) of a group's cycles delayed by ``shift`` (C,) s and offset by
    their recording's ``offsets`` (m)."""
    grid = jnp.arange(group.n, dtype=jnp.float64) * group.dt
    lift = jax.vmap(_delayed, (0, 0, 0, None))(shift, lift, group.n_cycle, grid)
    return lift + offsets[group.rec][:, None]


def _delayed(shift, lift, n_cyc, grid):
    """``lift`` (samples of one cycle, valid for the first ``n_cyc``) delayed by
    ``shift`` s by linear interpolation, held at the cycle's first and last sample (as
    ``np.interp`` clamps at the ends of the cycle's own grid)."""
    held = lift[jnp.minimum(jnp.arange(grid.shape[0]), n_cyc - 1)]
    return jnp.interp(grid - shift, grid, held)


def huber(r, scale):
    """Residual transform whose square is 2 x the Huber loss (C1 at |r| = scale)."""
    a = jnp.abs(r)
    big = a > scale
    safe = jnp.where(big, 2.0 * scale * a - scale**2, 1.0)
    return jnp.where(big, jnp.sign(r) * jnp.sqrt(safe), r)

"""A fitting problem: bench recordings as batched experiments, and their residuals.

Every cycle of every recording is its own experiment: it runs one solenoid period of the
level-one model from its own initial state, at its own drive (the supply pressure of that
cycle where the recording has a supply channel, else the stated one), and its samples are
compared with the measured lift. Cycles of the same length and sample period form a
*group*, simulated as the lanes of one ``epvajax.simulate_batch`` solve.

Initial state of a cycle (``warmup``): ``"recording"`` (default) runs one period from rest
at the recording's nominal drive and starts every cycle of that recording from its end
state (the state a continuously running bench is in: the chamber gas is not back at rest
after a period, see docs/FITTING.md); ``"cycle"`` does that warm-up per cycle at the cycle's
own drive (twice the cost); ``"rest"`` starts every cycle from ``rest_state``.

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
from epvajax._bench_csv import Recording
from epvajax._level_one import rest_state
from epvajax._simulate import simulate_batch, simulate_cycle
from epvajax._units import MM, PSI

from ._bijectors import Interval

NUISANCE_KINDS = ("offset", "supply")
#: Per-cycle nuisances (solenoid delay jitter): ``shift`` delays the cycle's whole response
#: (solenoid 1's delay), ``lag`` corrects solenoid 2's lag within the cycle (the second
#: solenoid's delay relative to the first). The ``shift`` columns of the Jacobian are
#: forward-mode; the ``lag`` columns central differences (``LAG_FD_STEP``) by default,
#: forward-mode through the batched solver's switching-time derivatives on request
#: (``_Model(lag_fd=False)``; measured slower and, at the fit's tolerances, less accurate:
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


class Group(eqx.Module):
    """Cycles of one length ``n`` at one sample period ``dt`` (leading axis: cycles)."""

    meas: jnp.ndarray  # (C, n) measured lift, m (0 where masked)
    mask: jnp.ndarray  # (C, n) bool: sample exists
    drive: Drive  # leaves (C,): each cycle's drive
    rec: jnp.ndarray  # (C,) int: recording index of each cycle
    warm_drive: Drive  # leaves (W,): the nominal drive of each recording in the group
    warm_rec: jnp.ndarray  # (W,) int: the recording of each warm-up lane
    warm_lane: jnp.ndarray  # (C,) int: each cycle's warm-up lane
    n: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)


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


def build_groups(selections: list[Selection]) -> tuple[Group, ...]:
    """Batch the selected cycles of all recordings into groups of equal shape."""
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
            supply = float(np.mean(rec.supply[s])) if rec.supply is not None else float(nominal.supply)
            oil = float(np.mean(rec.oil[s])) if rec.oil is not None else float(nominal.oil)
            drive = (supply, oil, float(nominal.period), float(nominal.on_time), float(nominal.lag))
            warm = tuple(float(getattr(nominal, f)) for f in Drive.__dataclass_fields__)
            buckets.setdefault((n, dt), []).append((meas, mask, drive, r, warm))
    groups = []
    for (n, dt), items in buckets.items():
        meas, mask, drive, rec, warm = zip(*items)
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
            n=n,
            dt=dt,
        ))
    return tuple(groups)


def _shift_supply(drive: Drive, dp):
    return Drive(drive.supply + dp, drive.oil, drive.period, drive.on_time, drive.lag)


def group_lift(params, group: Group, offsets, supply_dp, warmup: str, adjoint: str,
               shift=None, dlag=None, rtol=None, max_steps=None):
    """Model lift of every cycle of a group, (C, n), m, with the nuisance corrections.

    ``shift`` (C,) s delays each cycle's response (linear interpolation on the sample
    grid, as ``epvajax._synth`` does); ``dlag`` (C,) s is added to solenoid 2's lag
    (as ``epvajax._synth`` realises the second solenoid's jitter).
    """
    n, dt = group.n, group.dt
    c = group.meas.shape[0]
    shift = jnp.zeros(c) if shift is None else shift
    dlag = jnp.zeros(c) if dlag is None else dlag
    grid = jnp.arange(n, dtype=jnp.float64) * dt
    tol = {} if rtol is None else dict(rtol=rtol, atol=rtol)
    if max_steps is not None:
        tol["max_steps"] = int(max_steps)
    drives = _shift_supply(group.drive, supply_dp[group.rec])
    lag = jnp.clip(drives.lag + dlag, 0.0, drives.on_time - dt)  # keep 0 <= lag < on-time
    cyc_drives = Drive(drives.supply, drives.oil, drives.period, drives.on_time, lag)
    if adjoint == "forward":
        # the batched segment solver (epvajax.simulate_batch): all cycles of the group as
        # lanes of one solve, forward-differentiable also in the lag
        if warmup == "rest":
            y0 = None
        elif warmup == "cycle":
            _, y0 = simulate_batch(params, drives, n_samples=n, dt=dt, **tol)
        else:
            wd = _shift_supply(group.warm_drive, supply_dp[group.warm_rec])
            _, y_warm = simulate_batch(params, wd, n_samples=n, dt=dt, **tol)
            y0 = y_warm[group.warm_lane]
        trace, _ = simulate_batch(params, cyc_drives, y0, n_samples=n, dt=dt, **tol)
        lift = jax.vmap(lambda sh, x: jnp.interp(grid - sh, grid, x))(shift, trace.lift)
        return lift + offsets[group.rec][:, None], trace.result

    def one(drive, cyc_drive, lane, r, sh):  # diffrax per cycle (reverse mode)
        if warmup == "rest":
            y0 = rest_state(params, drive)
        else:
            wd = drive if warmup == "cycle" else jax.tree.map(
                lambda x: x[lane], _shift_supply(group.warm_drive, supply_dp[group.warm_rec]))
            _, y0 = simulate_cycle(params, wd, rest_state(params, wd), n, dt, adjoint=adjoint,
                                   **tol)
        trace, _ = simulate_cycle(params, cyc_drive, y0, n, dt, adjoint=adjoint, **tol)
        lift = jnp.interp(grid - sh, grid, trace.lift)
        return lift + offsets[r], trace.result

    return jax.vmap(one)(drives, cyc_drives, group.warm_lane, group.rec, shift)


def huber(r, scale):
    """Residual transform whose square is 2 x the Huber loss (C1 at |r| = scale)."""
    a = jnp.abs(r)
    big = a > scale
    safe = jnp.where(big, 2.0 * scale * a - scale**2, 1.0)
    return jnp.where(big, jnp.sign(r) * jnp.sqrt(safe), r)

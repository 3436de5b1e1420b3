"""Synthetic bench recordings from the level-one model, with a real bench's imperfections.

There are no public measurements of this actuator, so the bench files shipped in ``data/``
are made here, from stated true parameters. Each imperfection is off unless asked for:

- ``noise``: laser displacement sensor noise, white Gaussian, standard deviation in m
  (the optoNCDT-class sensor of Sec. 2.4.1; 10-20 um is typical at 25 kHz);
- ``resolution``: quantisation step of the lift channel, m (a 12-bit converter over a
  20 mm range gives 4.9 um);
- ``offset``: constant sensor offset added to the lift, m (a mis-zeroed sensor);
- ``ripple``: cycle-to-cycle supply-pressure ripple, standard deviation in Pa: each cycle
  runs at its own supply pressure ``supply + N(0, ripple^2)``, constant within the cycle;
- ``jitter``: solenoid delay jitter, standard deviation in s: in each cycle solenoid 1's
  response is late by ``j1 ~ N(0, jitter^2)`` and solenoid 2's by an independent ``j2``,
  while the recorded commands stay on the controller's grid;
- ``supply_error``: the true mean supply differs from the stated (metadata) one, Pa.

Cycles are chained (each starts from the previous one's end state), as on a bench that runs
continuously, after one unrecorded warm-up period from rest at the nominal drive. Jitter is
realised exactly for the model: solenoid 2's lag inside the cycle becomes ``lag + j2 - j1``
and the whole simulated response is delayed by ``j1`` (linear interpolation on the sample
grid; before the shifted start the state is the cycle's start).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import Drive, OperatingPoint
from .._params import Params, params_to_dict
from ..level_one import rest_state, simulate_cycle
from ..units import BENCH_DT, MM, MS, PSI
from ._csv import Recording, split_cycles


def _check_nonneg(name, v):
    if v is None:
        return 0.0
    v = float(v)
    if not np.isfinite(v) or v < 0:
        raise EpvaError(f"{name} must be a finite number >= 0, got {v!r}")
    return v


@functools.partial(jax.jit, static_argnames="n")
def _run_cycles(params: Params, drives: Drive, shifts, y0, n: int):
    dt = BENCH_DT

    def body(y, xs):
        drive, shift = xs
        trace, y_end = simulate_cycle(params, drive, y, n, dt)
        grid = jnp.arange(n, dtype=jnp.float64) * dt
        src = grid - shift

        def sh(x):  # delayed by `shift`; np.interp-style clamping at both ends
            return jnp.interp(src, grid, x)

        out = (sh(trace.lift), sh(trace.sol1_current), sh(trace.sol2_current), trace.result)
        return y_end, out

    _, outs = jax.lax.scan(body, y0, (drives, shifts))
    return outs


def _check_imperfections(cycles, noise, resolution, offset, ripple, jitter, supply_error):
    """The imperfections as floats in SI (``None`` -> 0), checked: ``noise``, ``resolution``,
    ``ripple``, ``jitter`` finite and >= 0, ``offset`` and ``supply_error`` finite."""
    if isinstance(cycles, bool) or not isinstance(cycles, (int, np.integer)) or cycles < 1:
        raise EpvaError(f"cycles must be a whole number >= 1, got {cycles!r}")
    noise = _check_nonneg("noise", noise)
    resolution = _check_nonneg("resolution", resolution)
    ripple = _check_nonneg("ripple", ripple)
    jitter = _check_nonneg("jitter", jitter)
    offset = 0.0 if offset is None else float(offset)
    supply_error = 0.0 if supply_error is None else float(supply_error)
    if not (np.isfinite(offset) and np.isfinite(supply_error)):
        raise EpvaError("offset and supply_error must be finite")
    return dict(noise=noise, resolution=resolution, offset=offset, ripple=ripple,
                jitter=jitter, supply_error=supply_error)


def _cycle_drives(drive: Drive, cycles: int, imp: dict, rng):
    """Each cycle's :class:`Drive` (supply ripple and solenoid jitter drawn from ``rng``, in
    that order) and solenoid 1's delay ``j1`` (cycles,), s."""
    period = float(drive.period)
    supply = float(drive.supply) + imp["supply_error"] + imp["ripple"] * rng.standard_normal(cycles)
    j1 = imp["jitter"] * rng.standard_normal(cycles)
    j2 = imp["jitter"] * rng.standard_normal(cycles)
    lag = float(drive.lag) + j2 - j1
    lag = np.clip(lag, 0.0, float(drive.on_time) - BENCH_DT)  # keep 0 <= lag < on-time
    drives = Drive(
        supply=jnp.asarray(supply),
        oil=jnp.full((cycles,), float(drive.oil)),
        period=jnp.full((cycles,), period),
        on_time=jnp.full((cycles,), float(drive.on_time)),
        lag=jnp.asarray(lag),
    )
    return drives, supply, j1


def _simulate_cycles(params: Params, op: OperatingPoint, drive: Drive, drives: Drive, j1, n: int):
    """The chained cycles after one unrecorded warm-up period at the nominal drive: lift and
    solenoid currents (cycles, n). Raises :class:`epvajax.EpvaError` if a solve fails."""
    # A bench records a valve that is already running, and the chamber gas is not back at
    # its rest state after a period.
    d1 = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), drive)
    _, y0 = simulate_cycle(params, d1, rest_state(params, d1), n, BENCH_DT)
    lift, i1, i2, result = _run_cycles(params, drives, jnp.asarray(j1), y0, n)
    result = np.asarray(result)
    if np.any(result != 0):
        k = int(np.flatnonzero(result != 0)[0])
        raise EpvaError(
            f"the level-one solve failed in cycle {k} at {op.supply_psi:g} psi, "
            f"{op.period_ms:g} ms, duty {op.duty:g}, lag {op.lag_ms:g} ms"
        )
    return lift, i1, i2


def _sensor(lift, imp: dict, rng) -> np.ndarray:
    """The lift as the sensor records it, flattened: offset, noise (from ``rng``), then
    quantisation to the resolution."""
    lift = np.asarray(lift).reshape(-1) + imp["offset"]
    if imp["noise"]:
        lift = lift + imp["noise"] * rng.standard_normal(lift.shape)
    if imp["resolution"]:
        lift = np.round(lift / imp["resolution"]) * imp["resolution"]
    return lift


def _commands(drive: Drive, cycles: int, n: int):
    """Time (s) and the two solenoid commands (0/1) on the sample grid, edges at the nearest
    sample of the controller's nominal timing."""
    k = np.arange(cycles * n)
    t = k * BENCH_DT
    ph = np.mod(k, n) * BENCH_DT
    on, lg = float(drive.on_time), float(drive.lag)
    half = 0.5 * BENCH_DT
    s1 = (ph < on - half).astype(np.float64)
    s2 = ((ph >= lg - half) & (ph < lg + on - half)).astype(np.float64)
    return t, s1, s2


def _synth_metadata(params: Params, imp: dict, seed: int) -> dict:
    """The metadata of a synthetic recording: provenance, true parameters, imperfections in
    the file's units (mm, psi, ms) and the seed."""
    return {
        "synthetic": True,
        "provenance": "epvajax synth: level-one model (chapter 2) with the true_parameters "
        "below; NOT a measurement",
        "model": "level_one",
        "true_parameters": params_to_dict(params),
        "imperfections": {
            "noise_mm": imp["noise"] / MM,
            "resolution_mm": imp["resolution"] / MM,
            "offset_mm": imp["offset"] / MM,
            "ripple_psi": imp["ripple"] / PSI,
            "jitter_ms": imp["jitter"] / MS,
            "supply_error_psi": imp["supply_error"] / PSI,
        },
        "seed": int(seed),
        "warmup_cycles": 1,
    }


def synthesize(
    params: Params,
    op: OperatingPoint,
    cycles: int = 1,
    *,
    noise: float | None = None,
    resolution: float | None = None,
    offset: float | None = None,
    ripple: float | None = None,
    jitter: float | None = None,
    supply_error: float | None = None,
    seed: int = 0,
    supply_channel: bool = True,
    currents: bool = True,
) -> tuple[Recording, dict]:
    """A synthetic bench recording at one operating point.

    **Arguments:**

    - `params`: the true parameters (:class:`epvajax.Params`).
    - `op`: the stated operating point (what the metadata will say).
    - `cycles`: number of solenoid periods.
    - `noise`, `resolution`, `offset`, `ripple`, `jitter`, `supply_error`: the
      imperfections in SI (m, m, m, Pa, s, Pa); each ``None``/0 = off (module docstring).
    - `seed`: seed of NumPy's random generator (same seed, same file).
    - `supply_channel`: record the supply transducer (``supply_pa`` column: each cycle's
      true supply); `currents`: record the solenoid currents.

    **Returns:** ``(recording, metadata)``, ready for :func:`write_bench_csv`; the metadata
    says the file is synthetic, with the true parameters and every imperfection's setting.
    """
    imp = _check_imperfections(cycles, noise, resolution, offset, ripple, jitter, supply_error)
    rng = np.random.default_rng(seed)
    drive = op.drive()
    n = int(np.floor(float(drive.period) / BENCH_DT + 1e-9))
    drives, supply, j1 = _cycle_drives(drive, cycles, imp, rng)
    lift, i1, i2 = _simulate_cycles(params, op, drive, drives, j1, n)
    lift = _sensor(lift, imp, rng)
    t, s1, s2 = _commands(drive, cycles, n)
    channels = {}
    if currents:
        channels.update(
            sol1_current=np.asarray(i1).reshape(-1), sol2_current=np.asarray(i2).reshape(-1)
        )
    if supply_channel:
        channels["supply"] = np.repeat(supply, n)
    rec = Recording(
        t=t, lift=lift, sol1_cmd=s1, sol2_cmd=s2, cycle=split_cycles(s1), op=op,
        source="<synthetic>", **channels,
    )
    return rec, _synth_metadata(params, imp, seed)

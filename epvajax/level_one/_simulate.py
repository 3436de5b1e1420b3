"""Integrating the level-one model with diffrax: single points, cycles and matrices.

Solver: explicit Tsit5 with a PID step-size controller on the state scaled by
``STATE_SCALE`` (one relative and absolute tolerance for every component), and the solenoid
edges handed to the controller as jump times so that no step straddles a discontinuity.
The PI coefficients (pcoeff 0.4, icoeff 0.3) halve the rejected steps of the default
integral controller (``benchmarks/level_one.py``). Forward mode and the batched forms use the
batched segment solver of the solver layer (the same Tsit5 and step rule, one loop for many
lanes); reverse mode the discrete adjoint of diffrax's recorded steps.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import Drive, OperatingPoint, stack_drives
from .._params import Params, check_params
from .._sharding import shard_map_batch
from .._solver import diffrax_solve, solve_segments, stored_step_solve
from ..units import BENCH_DT
from ._model import (
    I1,
    I2,
    LIFT_INDEX,
    M_IN,
    P_L,
    P_P,
    STATE_SCALE,
    VELOCITY_INDEX,
    X1,
    X2,
    W,
    Z,
    commands,
    level_one_derivatives,
    level_one_terms,
    observe,
    rest_state,
)

#: Default tolerances on the scaled state (see the work-precision table in the README).
RTOL = 1e-6
ATOL = 1e-6
#: Step budget per simulated period (a 100 ms cycle takes ~1,400 steps at the default
#: tolerance). In reverse mode it also sizes the stored steps (max_steps x 20 states, and
#: the per-step sample cotangents, max_steps x 7 x 20, about 4.6 MB a period).
MAX_STEPS = 4096



def step_budget(cycles: int, rtol=RTOL, atol=ATOL) -> int:
    """The default step budget of a solve over ``cycles`` periods: :data:`MAX_STEPS` per
    period at the default tolerances, times ``(tol_default / tol) ** (1/5)`` for a tighter
    ``tol = min(rtol, atol)`` (the steps of a fifth-order method grow so), so that a tight
    tolerance still ends its solve (at rtol 1e-11, 10x). Tolerances that are not concrete
    numbers get the default budget."""
    try:
        tol = min(float(rtol), float(atol))
    except (TypeError, jax.errors.ConcretizationTypeError):
        return MAX_STEPS * int(cycles)
    factor = max(1.0, (min(RTOL, ATOL) / tol) ** 0.2) if tol > 0 else 1.0
    return int(np.ceil(round(factor * MAX_STEPS, 6))) * int(cycles)


_SCALE = np.asarray(STATE_SCALE)  # NumPy: importing epvajax must not start a JAX backend


class Trace(eqx.Module):
    """A simulated (or measured) lift trace and the states beside it. Time axis last.

    Fields (SI): ``t`` s; ``lift`` m; ``velocity`` m/s; ``chamber_pressure`` and
    ``oil_pressure`` and ``outlet_pressure`` Pa absolute; ``inlet_valve`` and
    ``outlet_valve`` m; ``spool1``, ``spool2`` m; ``sol1_current``, ``sol2_current`` A;
    ``sol1_cmd``, ``sol2_cmd`` 0/1; ``air_mass_in`` kg (cumulative from the start);
    ``result`` int (0 = the solve succeeded; see ``diffrax.RESULTS``).
    """

    t: jnp.ndarray
    lift: jnp.ndarray
    velocity: jnp.ndarray
    chamber_pressure: jnp.ndarray
    oil_pressure: jnp.ndarray
    outlet_pressure: jnp.ndarray
    inlet_valve: jnp.ndarray
    outlet_valve: jnp.ndarray
    spool1: jnp.ndarray
    spool2: jnp.ndarray
    sol1_current: jnp.ndarray
    sol2_current: jnp.ndarray
    sol1_cmd: jnp.ndarray
    sol2_cmd: jnp.ndarray
    air_mass_in: jnp.ndarray
    result: jnp.ndarray


def _vector_field_scaled(t, u, args):
    params, drive = args
    return level_one_derivatives(t, u * _SCALE, params, drive) / _SCALE


def _adjoint(adjoint):
    if adjoint is None or adjoint == "reverse":
        return diffrax.RecursiveCheckpointAdjoint()
    if adjoint == "forward":
        return diffrax.ForwardMode()
    if isinstance(adjoint, diffrax.AbstractAdjoint):
        return adjoint
    raise EpvaError(f"adjoint must be 'reverse', 'forward' or a diffrax adjoint, "
                    f"got {adjoint!r}")


def _edges(drive: Drive, cycles: int):
    """Solenoid edge times over ``cycles`` periods (the jump times), shape (4 * cycles,)."""
    k = jnp.arange(cycles, dtype=jnp.float64)[:, None] * drive.period
    per = jnp.stack([drive.lag, drive.on_time, drive.lag + drive.on_time, drive.period])
    return (k + per[None, :]).reshape(-1)


def _segments(drive: Drive, cycles: int):
    """Segment edges and the solenoid commands in each segment, over ``cycles`` periods.

    Returns ``(edges, cmds)``: ``edges`` of shape (4 cycles + 1,) from 0 to ``cycles *
    period`` (each period cut at the sorted switching times lag, on_time, lag + on_time,
    clipped into the period), and ``cmds`` of shape (4 cycles, 2), the commands (c1, c2) of
    each segment. The edges are differentiable functions of the drive's timing.
    """
    per = drive.period
    inner = jnp.sort(
        jnp.clip(jnp.stack([drive.lag, drive.on_time, drive.lag + drive.on_time]), 0.0, per)
    )
    one = jnp.concatenate([jnp.zeros(1, dtype=inner.dtype), inner])
    starts = (jnp.arange(cycles, dtype=inner.dtype)[:, None] * per + one[None, :]).reshape(-1)
    edges = jnp.concatenate([starts, (cycles * per)[None]])
    mids = jax.lax.stop_gradient(0.5 * (edges[:-1] + edges[1:]))
    c1, c2 = commands(mids, jax.lax.stop_gradient(drive))
    return edges, jnp.stack([c1, c2], axis=-1)


#: The batched solver's fields are jitted with ``inline=True``: JAX then traces the 20-state
#: field once per argument shape and reuses that trace at each of the solver's several calls
#: (first stage, stages, the derivative's loops), and inlines it, so the compiled program
#: is the same as without the jit (bit for bit the same results). The default fit's
#: residual program traces in 0.14 s instead of 1.2 s (docs/RESULTS.md, fit cost).
@functools.partial(jax.jit, inline=True)
def _segment_field(u, lane, cmd):
    """The scaled vector field of one lane in one segment (the batched solver's field)."""
    params, drive = lane
    return level_one_derivatives(0.0, u * _SCALE, params, drive, cmds=(cmd[0], cmd[1])) / _SCALE


def _segment_commands(ts, lane):
    """The solenoid commands (c1, c2) at the times ``ts``, shape ts.shape + (2,)."""
    c1, c2 = commands(ts, lane[1])
    return jnp.stack([c1, c2], axis=-1)


_SCALE_F = tuple(float(x) for x in _SCALE)


@functools.partial(jax.jit, inline=True)
def _segment_terms(u, lane, cmd):
    """``_segment_field`` term by term: ``u`` a tuple of the 20 scaled components, and the
    scaled rates returned as a tuple (the batched solver's one-lane forward-mode layout)."""
    params, drive = lane
    y = tuple(uc * sc for uc, sc in zip(u, _SCALE_F))
    rates = level_one_terms(0.0, y, params, drive, cmds=(cmd[0], cmd[1]))
    return tuple(r / sc for r, sc in zip(rates, _SCALE_F))


def _solve_batch(
    params_b, drives, y0_b, cycles, n_samples, dt, rtol, atol, max_steps, save=None,
    sensitivity_error_control=True,
):
    """Many lanes at once with the batched segment solver; all leaves batched.

    Returns ``(ys (B, n, N) SI, y_end (B, N) SI, result (B,), num_steps (B,))``; with
    ``save`` (state indices) ``ys`` holds only those columns.
    """
    edges, cmds = jax.vmap(lambda d: _segments(d, cycles))(drives)
    ys, yend, result, nsteps = solve_segments(
        _segment_field,
        y0_b / _SCALE[None, :],
        edges,
        (params_b, drives),
        cmds,
        n_samples,
        dt,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        save=save,
        field_terms=_segment_terms,
        sensitivity_error_control=sensitivity_error_control,
    )
    cols = _SCALE if save is None else _SCALE[np.asarray(save, dtype=int)]
    return ys * cols[None, None, :], yend * _SCALE[None, :], result, nsteps


def solve_batch(
    params_b, drives, y0_b, cycles: int, n_samples: int, dt: float = BENCH_DT, *,
    rtol: float = RTOL, atol: float = ATOL, max_steps: int = MAX_STEPS, save=None,
    sensitivity_error_control: bool = True,
):
    """Many independent lanes in one batched Tsit5 solve (forward-differentiable).

    **Arguments:**

    - `params_b`, `drives`: :class:`Params` and :class:`Drive` whose every leaf has a
      leading lane axis B (see :func:`broadcast_params`).
    - `y0_b`: initial states (B, 20), SI, at t = 0 of each lane.
    - `cycles`, `n_samples`, `dt`: periods simulated and the output grid ``j dt``,
      j < n_samples (samples past a lane's end are extrapolated: mask them).
    - `rtol`, `atol`, `max_steps`: tolerances on the scaled state and the step budget.
    - `save`: optional state indices to sample (e.g. ``(LIFT_INDEX,)``).
    - `sensitivity_error_control`: whether forward-mode tangents enter the step's error
      norm (default; see :func:`simulate`).

    **Returns:** ``(ys, y_end, result, num_steps)``: ``ys`` (B, n_samples, N) SI with N
    the saved states, ``y_end`` (B, 20), ``result`` (B,) 0 ok / 1 step budget exhausted,
    ``num_steps`` (B,).
    """
    return _solve_batch(params_b, drives, y0_b, cycles, n_samples, dt, rtol, atol, max_steps,
                        save=save, sensitivity_error_control=sensitivity_error_control)


def broadcast_params(params, n_points: int):
    """``params`` with every leaf given a leading lane axis of ``n_points`` (leaves that
    have one keep it)."""
    return _broadcast_params(params, n_points)


def sample_count(duration: float, dt: float) -> int:
    """Samples of a grid ``j dt`` that fall inside ``duration`` (both s)."""
    return _sample_count(duration, dt)


def _broadcast_params(params, n_points):
    """Give every leaf a leading batch axis of ``n_points`` (leaves that have one keep it)."""

    def one(x):
        x = jnp.asarray(x)
        if x.ndim and x.shape[0] == n_points:
            return x
        return jnp.broadcast_to(x, (n_points,) + x.shape)

    return jax.tree_util.tree_map(one, params)


def _traces_batch(params_b, drives, y0_b, cycles, n_samples, dt, rtol, atol, max_steps,
                  sensitivity_error_control=True):
    """Batched traces (leading points axis) on a common grid, NaN past each lane's end."""
    ys, yend, result, nsteps = _solve_batch(
        params_b, drives, y0_b, cycles, n_samples, dt, rtol, atol, max_steps,
        sensitivity_error_control=sensitivity_error_control,
    )
    grid = jnp.arange(n_samples, dtype=jnp.float64) * dt

    def one(p, d, y, r):
        valid = grid < cycles * d.period
        return _trace_from_states(grid, y, p, d, r, valid)

    return jax.vmap(one)(params_b, drives, ys, result), yend, nsteps


def _solve(params, drive, y0, t0, t1, ts, jump_ts, adjoint, rtol, atol, max_steps,
           sensitivity_error_control=True):
    """One diffeqsolve from t0 to t1 saving at ts (clipped into [t0, t1]) and at t1.

    ``adjoint`` None or ``"reverse"``: reverse mode by the discrete adjoint of the recorded
    steps (the solver layer's stored-step adjoint; undifferentiated, the plain diffrax
    solve). With ``sensitivity_error_control`` the recorded steps are those of a forward
    pass that keeps one tangent's error within the tolerance too (``held_steps="one"``),
    else the steps the state's error chose. A diffrax adjoint instance is used as given.
    """
    reverse = adjoint is None or (isinstance(adjoint, str) and adjoint == "reverse")
    if reverse and isinstance(t0, float) and t0 == 0.0:
        held = "one" if sensitivity_error_control else None
        solve = stored_step_solve(
            _vector_field_scaled, _segment_field, _segment_commands, int(max_steps),
            held_steps=held,
        )
        us, uend, result, nsteps = solve(
            params, drive, jnp.asarray(y0) / _SCALE, ts, jump_ts, jnp.asarray(t1, jnp.float64),
            jnp.asarray(rtol, jnp.float64), jnp.asarray(atol, jnp.float64),
        )
        return us * _SCALE[None, :], uend * _SCALE, result, nsteps
    sol = diffrax_solve(
        _vector_field_scaled, (params, drive), y0 / _SCALE, t1, ts, jump_ts, rtol, atol,
        max_steps, t0=t0, adjoint=_adjoint(adjoint),
    )
    ys, yend = sol.ys
    return ys * _SCALE[None, :], yend[-1] * _SCALE, sol.result._value, sol.stats["num_steps"]


def _trace_from_states(ts, ys, params, drive, result, valid=None):
    obs = jax.vmap(lambda t, y: observe(t, y, params, drive))(ts, ys)
    fields = dict(
        t=ts,
        lift=ys[:, LIFT_INDEX],
        velocity=ys[:, VELOCITY_INDEX],
        chamber_pressure=ys[:, P_P],
        oil_pressure=obs["p_oil"],
        outlet_pressure=ys[:, P_L],
        inlet_valve=ys[:, W],
        outlet_valve=ys[:, Z],
        spool1=ys[:, X1],
        spool2=ys[:, X2],
        sol1_current=ys[:, I1],
        sol2_current=ys[:, I2],
        sol1_cmd=obs["c1"],
        sol2_cmd=obs["c2"],
        air_mass_in=ys[:, M_IN],
    )
    if valid is not None:
        fields = {k: (v if k == "t" else jnp.where(valid, v, jnp.nan)) for k, v in fields.items()}
    return Trace(**fields, result=jnp.asarray(result))


def _sample_count(duration: float, dt: float) -> int:
    return int(np.floor(duration / dt + 1e-9))


@functools.partial(jax.jit, static_argnames=("cycles", "n_samples", "adjoint", "max_steps",
                                             "sensitivity_error_control"))
def _simulate_drive(params, drive, y0, cycles, n_samples, dt, adjoint, rtol, atol, max_steps,
                    sensitivity_error_control=True):
    if isinstance(adjoint, str) and adjoint == "forward":
        lane = lambda x: jnp.asarray(x)[None]  # noqa: E731
        traces, yend, nsteps = _traces_batch(
            jax.tree_util.tree_map(lane, params),
            jax.tree_util.tree_map(lane, drive),
            jnp.asarray(y0)[None],
            cycles,
            n_samples,
            dt,
            rtol,
            atol,
            max_steps,
            sensitivity_error_control,
        )
        return jax.tree_util.tree_map(lambda x: x[0], traces), yend[0], nsteps[0]
    t1 = cycles * drive.period
    grid = jnp.arange(n_samples, dtype=jnp.float64) * dt
    valid = grid < t1
    ts = jnp.minimum(grid, t1)
    ys, yend, result, nsteps = _solve(
        params, drive, y0, 0.0, t1, ts, _edges(drive, cycles), adjoint, rtol, atol, max_steps,
        sensitivity_error_control,
    )
    return _trace_from_states(grid, ys, params, drive, result, valid), yend, nsteps


def _static(fn, adjoint):
    """``fn`` (jitted, or cached, with ``adjoint`` a static argument) where ``adjoint`` can
    be hashed (a string, None, most diffrax adjoints); else the function it wraps, which then
    runs under the caller's jit (``diffrax.BacksolveAdjoint`` carries a dict)."""
    try:
        hash(adjoint)
    except TypeError:
        return fn.__wrapped__
    return fn


def _as_drive(op) -> Drive:
    if isinstance(op, OperatingPoint):
        return op.drive()
    if isinstance(op, Drive):
        return op
    raise EpvaError(f"op must be an OperatingPoint or a Drive, got {type(op).__name__}")


def _concrete_period(op) -> float:
    """The period in seconds as a Python float (it sizes the output, so must be static)."""
    if isinstance(op, OperatingPoint):
        return op.period_ms * 1e-3
    try:
        return float(op.period)
    except (TypeError, jax.errors.ConcretizationTypeError):
        raise EpvaError(
            "simulate needs a concrete period to size its output; under jit or vmap pass an "
            "OperatingPoint, or use simulate_cycle with an explicit n_samples"
        ) from None


def _check_cycles(cycles):
    if isinstance(cycles, bool) or not isinstance(cycles, (int, np.integer)) or cycles < 1:
        raise EpvaError(f"cycles must be a whole number >= 1, got {cycles!r}")
    return int(cycles)


def simulate(
    params: Params,
    op,
    cycles: int = 1,
    *,
    dt: float = BENCH_DT,
    adjoint=None,
    rtol: float = RTOL,
    atol: float = ATOL,
    y0=None,
    max_steps: int | None = None,
    sensitivity_error_control: bool = True,
) -> Trace:
    """Simulate the level-one model at one operating point over whole solenoid periods.

    **Arguments:**

    - `params`: :class:`epvajax.Params` (differentiable: every leaf may be traced).
    - `op`: an :class:`epvajax.OperatingPoint` or an SI :class:`epvajax.Drive`.
    - `cycles`: number of solenoid periods, starting from rest (or from `y0`).
    - `dt`: sample period of the returned trace, s (default the bench's 40 us).
    - `adjoint`: ``"reverse"`` (default; diffrax's Tsit5, for ``jax.grad`` by the discrete
      adjoint of its recorded steps, which also gives derivatives with respect to the
      switching times), a ``diffrax.AbstractAdjoint`` used as given, or ``"forward"`` (the
      batched segment solver, the same Tsit5 and step rule, for ``jax.jvp``/``jax.jacfwd``;
      it also carries derivatives with respect to the switching times ``drive.lag`` and
      ``drive.on_time``). Undifferentiated, both are the same plain solve.
    - `rtol`, `atol`: tolerances on the scaled state.
    - `y0`: initial state (default :func:`epvajax.rest_state`).
    - `max_steps`: solver step budget (default :func:`step_budget`: ``MAX_STEPS`` per
      period, more at tolerances tighter than the default). Where it runs out,
      ``Trace.result`` is nonzero and the samples after the failure are NaN;
      :func:`check_trace` turns that into an error naming the point.
    - `sensitivity_error_control`: whether the step-size controller of a differentiated
      solve sees the derivatives' local error as well as the state's (default True: the
      derivatives are then right at every tolerance, docs/MODEL.md "Integration").
      Forward mode: every tangent is in the error norm (CVODES's full error control of
      forward sensitivities). Reverse mode: the forward pass integrates one tangent, along
      a fixed direction in the differentiated inputs, in the error norm, and the discrete
      adjoint runs over the steps it accepted (under ``jax.grad`` the values are those of
      that finer solve, within the tolerance of the plain one); about 2x the cost of the
      plain reverse pass. False: the steps the state's error chose, and the exact
      derivative of that discrete solve, cheaper, but it can blow up where those steps sit
      past a stiff contact's stability limit. No effect on undifferentiated values.

    **Returns:** a :class:`Trace` sampled at ``t = 0, dt, 2 dt, ...`` up to the end.

    A solver failure does not raise inside the solve; ``trace.result`` is nonzero. Use
    :func:`check_trace` to turn it into an error naming the point. Concrete parameters
    outside their ranges raise :class:`epvajax.EpvaError` first
    (:func:`epvajax.check_params`; traced ones are not checked).
    """
    cycles = _check_cycles(cycles)
    check_params(params, "simulate")
    drive = _as_drive(op)
    duration = cycles * _concrete_period(op)
    n = _sample_count(duration, dt)
    y_init = rest_state(params, drive) if y0 is None else jnp.asarray(y0)
    max_steps = step_budget(cycles, rtol, atol) if max_steps is None else int(max_steps)
    trace, _, _ = _static(_simulate_drive, adjoint)(
        params, drive, y_init, cycles, n, dt, adjoint, rtol, atol, max_steps,
        bool(sensitivity_error_control),
    )
    return trace


def simulate_cycle(
    params: Params,
    drive: Drive,
    y0,
    n_samples: int,
    dt: float = BENCH_DT,
    *,
    adjoint=None,
    rtol: float = RTOL,
    atol: float = ATOL,
    max_steps: int | None = None,
    sensitivity_error_control: bool = True,
):
    """One solenoid period from state ``y0``: jittable, vmappable and scannable.

    Time inside the cycle starts at 0 (solenoid 1 switches on at t = 0). ``n_samples`` is
    static; samples at or past the drive's period are NaN. Returns ``(trace, y_end)``
    with ``y_end`` the state at the end of the period (feed it to the next cycle).
    `adjoint`, `rtol`, `atol`, `max_steps` and `sensitivity_error_control` as for
    :func:`simulate`.
    """
    check_params(params, "simulate_cycle")
    trace, yend, _ = simulate_with_steps(
        params, drive, y0, 1, n_samples, dt, adjoint=adjoint, rtol=rtol, atol=atol,
        max_steps=max_steps, sensitivity_error_control=sensitivity_error_control,
    )
    return trace, yend


def simulate_with_steps(
    params: Params,
    drive: Drive,
    y0,
    cycles: int,
    n_samples: int,
    dt: float = BENCH_DT,
    *,
    adjoint=None,
    rtol: float = RTOL,
    atol: float = ATOL,
    max_steps: int | None = None,
    sensitivity_error_control: bool = True,
):
    """:func:`simulate` from the state ``y0`` with an explicit grid, and the solver's steps.

    **Arguments:** `params`, `drive` (an SI :class:`Drive`), `y0` (20,) SI, `cycles`
    periods from t = 0, `n_samples` samples of the grid ``j dt`` (s; static; NaN past the
    end), and `adjoint`, `rtol`, `atol`, `max_steps`, `sensitivity_error_control` as for
    :func:`simulate`.

    **Returns:** ``(trace, y_end, num_steps)``: the :class:`Trace`, the state at the end
    (20,) SI, and the steps the solver took (accepted and rejected), e.g. for a
    work-precision table.
    """
    check_params(params, "simulate_with_steps")
    cycles = _check_cycles(cycles)
    max_steps = step_budget(cycles, rtol, atol) if max_steps is None else max_steps
    return _static(_simulate_drive, adjoint)(
        params, drive, jnp.asarray(y0), _check_cycles(cycles), int(n_samples), dt, adjoint,
        rtol, atol, int(max_steps), bool(sensitivity_error_control),
    )


def simulate_matrix(
    params: Params,
    ops,
    cycles: int = 1,
    *,
    dt: float = BENCH_DT,
    adjoint=None,
    rtol: float = RTOL,
    atol: float = ATOL,
    max_steps: int | None = None,
    n_devices: int = 1,
    sensitivity_error_control: bool = True,
) -> Trace:
    """Simulate many operating points in one jitted, batched call.

    Every point is sampled on a common grid (``dt``) over the longest ``cycles * period``;
    samples past a point's own end are NaN. Returns a :class:`Trace` whose fields have a
    leading points axis (``lift`` of shape (points, samples)). With ``n_devices > 1`` the
    points are sharded over that many devices (``jax.sharding.Mesh``; padded to a multiple
    of it); the result equals the single-device one.

    ``adjoint``: the default (``None`` or ``"forward"``) is the batched segment solver
    (the fast path; forward-differentiable, including the switching times); ``"reverse"``
    is ``jax.vmap`` over :func:`simulate`'s reverse-mode solve, for ``jax.grad`` through
    the whole matrix. `sensitivity_error_control` as for :func:`simulate`. Concrete
    parameters are checked as by :func:`simulate`.
    """
    cycles = _check_cycles(cycles)
    check_params(params, "simulate_matrix")
    ops = list(ops)
    if not ops:
        raise EpvaError("simulate_matrix needs at least one operating point")
    drives = stack_drives([_as_drive(o) for o in ops])
    n = _sample_count(cycles * max(_concrete_period(o) for o in ops), dt)
    max_steps = step_budget(cycles, rtol, atol) if max_steps is None else int(max_steps)
    batched = adjoint is None or (isinstance(adjoint, str) and adjoint == "forward")
    control = bool(sensitivity_error_control)
    if batched and n_devices == 1:
        return _matrix_batch(
            params, drives, cycles, n, float(dt), float(rtol), float(atol), max_steps, control
        )
    if n_devices == 1:
        return _static(_simulate_drives, adjoint)(params, drives, cycles, n, dt, adjoint, rtol,
                                                  atol, max_steps, control)

    key = "batch" if batched else adjoint
    fn = _static(_batched_solver, key)(cycles, n, float(dt), key, float(rtol), float(atol),
                                       max_steps, control)
    n_points = drives.period.shape[0]
    return shard_map_batch(fn, (_broadcast_params(params, n_points), drives), n_devices)


def simulate_batch(
    params: Params,
    drives: Drive,
    y0=None,
    *,
    n_samples: int | None = None,
    cycles: int = 1,
    dt: float = BENCH_DT,
    rtol: float = RTOL,
    atol: float = ATOL,
    max_steps: int | None = None,
    sensitivity_error_control: bool = True,
):
    """Many independent runs in one batched solve: the fast path for Monte-Carlo, sweeps and
    fitting over many cycles.

    **Arguments:**

    - `params`: one :class:`Params` shared by all runs, or one whose leaves carry a leading
      batch axis (per-run parameters; scalar leaves are shared).
    - `drives`: a :class:`Drive` with a leading batch axis (see :func:`stack_drives`).
    - `y0`: initial states (B, 20), SI; default each run's :func:`rest_state`.
    - `n_samples`: samples of the common ``dt`` grid (static; default ``cycles`` times the
      longest period, which must then be concrete). Samples past a run's own end are NaN.
    - `cycles`: periods per run, from ``t = 0`` (solenoid 1 switches on at the start of each).
    - `sensitivity_error_control`: as for :func:`simulate` (forward-mode tangents in the
      step's error norm; default True).

    **Returns:** ``(trace, y_end)``: a :class:`Trace` with a leading batch axis and the
    states at each run's end, shape (B, 20). Jittable and forward-differentiable
    (``jax.jvp``, ``jax.jacfwd``; also in the switching times); not reverse-differentiable
    (use :func:`simulate` with ``adjoint="reverse"`` for ``jax.grad``). Concrete
    parameters are checked as by :func:`simulate`, every run's.
    """
    cycles = _check_cycles(cycles)
    check_params(params, "simulate_batch")
    if not isinstance(drives, Drive):
        raise EpvaError(
            f"drives must be a batched Drive (stack_drives), got {type(drives).__name__}"
        )
    if jnp.ndim(drives.period) != 1:
        raise EpvaError(
            "drives must have one leading batch axis, got period of shape "
            f"{jnp.shape(drives.period)}"
        )
    n_points = drives.period.shape[0]
    if n_samples is None:
        try:
            longest = float(jnp.max(drives.period))
        except (TypeError, jax.errors.ConcretizationTypeError):
            raise EpvaError(
                "simulate_batch needs n_samples under jit (the periods are traced)"
            ) from None
        n_samples = _sample_count(cycles * longest, dt)
    max_steps = step_budget(cycles, rtol, atol) if max_steps is None else int(max_steps)
    params_b = _broadcast_params(params, n_points)
    if y0 is None:
        y0 = jax.vmap(rest_state)(params_b, drives)
    y0 = jnp.asarray(y0)
    if y0.shape != (n_points, len(STATE_SCALE)):
        raise EpvaError(f"y0 must have shape ({n_points}, {len(STATE_SCALE)}), got {y0.shape}")
    trace, yend, _ = _traces_batch_jit(
        params_b, drives, y0, cycles, int(n_samples), float(dt), float(rtol), float(atol),
        max_steps, bool(sensitivity_error_control),
    )
    return trace, yend


_traces_batch_jit = jax.jit(
    _traces_batch,
    static_argnames=("cycles", "n_samples", "max_steps", "sensitivity_error_control"),
)


@functools.partial(jax.jit, static_argnames=("cycles", "n_samples", "max_steps", "control"))
def _matrix_batch(params, drives, cycles, n_samples, dt, rtol, atol, max_steps, control=True):
    params_b = _broadcast_params(params, drives.period.shape[0])
    return _matrix_body(params_b, drives, cycles, n_samples, dt, rtol, atol, max_steps,
                        control)


def _matrix_body(params_b, drives, cycles, n_samples, dt, rtol, atol, max_steps, control=True):
    """Batched traces from rest (the body of the plain and the sharded fast matrix)."""
    y0 = jax.vmap(rest_state)(params_b, drives)
    trace, _, _ = _traces_batch(params_b, drives, y0, cycles, n_samples, dt, rtol, atol,
                                max_steps, control)
    return trace


@functools.lru_cache(maxsize=16)
def _batched_solver(cycles, n_samples, dt, adjoint, rtol, atol, max_steps, control=True):
    """A batched (params, drive) -> Trace solver, one function object per setting (so that
    the sharded compilation is cached). ``adjoint == "batch"`` is the fast batched solver;
    ``control`` the sensitivities' error control."""

    if adjoint == "batch":
        return lambda batch: _matrix_body(*batch, cycles, n_samples, dt, rtol, atol, max_steps,
                                          control)
    settings = (cycles, n_samples, dt, adjoint, rtol, atol, max_steps, control)
    return lambda batch: jax.vmap(lambda p, d: _from_rest(p, d, *settings))(*batch)


@functools.partial(jax.jit, static_argnames=("cycles", "n_samples", "adjoint", "max_steps",
                                             "control"))
def _simulate_drives(params, drives, cycles, n_samples, dt, adjoint, rtol, atol, max_steps,
                     control=True):
    settings = (cycles, n_samples, dt, adjoint, rtol, atol, max_steps, control)
    return jax.vmap(lambda drive: _from_rest(params, drive, *settings))(drives)


def _from_rest(params, drive, cycles, n_samples, dt, adjoint, rtol, atol, max_steps,
               control=True):
    """One point's trace from rest (the body shared by the batched solvers)."""
    y0 = rest_state(params, drive)
    trace, _, _ = _simulate_drive.__wrapped__(
        params, drive, y0, cycles, n_samples, dt, adjoint, rtol, atol, max_steps, control
    )
    return trace


def thesis_matrix() -> list[OperatingPoint]:
    """The 18 operating points of Tables 2.1-2.2 (chapter 2, 4-valve head).

    30 psi: 100, 40 and 24 ms periods at 30 % duty; 40 psi: the same periods at 30 % and
    25 % duty; each with 3 ms and 5 ms between the solenoids.
    """
    pts = []
    for supply, duties in ((30.0, (0.30,)), (40.0, (0.30, 0.25))):
        for duty in duties:
            for period in (100.0, 40.0, 24.0):
                for lag in (3.0, 5.0):
                    pts.append(OperatingPoint(supply, period, duty, lag))
    # Order as the thesis's figures: 30 psi (2.12-2.14), 40 psi 30 % (2.15-2.17), 25 % (2.18-2.20)
    return pts


def check_trace(trace: Trace, label: str = "") -> Trace:
    """Raise :class:`EpvaError` naming the point if the solve behind ``trace`` failed.

    ``trace.result`` is diffrax's result code (0 = success); a batched trace (from
    :func:`simulate_matrix`) names the first failed point by its index.
    """
    res = np.atleast_1d(np.asarray(trace.result))
    bad = np.nonzero(res != 0)[0]
    if bad.size:
        code = int(res[bad[0]])
        messages = getattr(diffrax.RESULTS, "_index_to_message", [])
        msg = messages[code].strip().splitlines()[0] if 0 <= code < len(messages) else ""
        where = f" at {label}" if label else ""
        if res.size > 1:
            where += f" (point {int(bad[0])} of {res.size})"
        detail = f": {msg}" if msg else ""
        raise EpvaError(f"the level-one solve failed{where} (diffrax result {code}{detail})")
    return trace

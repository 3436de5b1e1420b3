"""Per-candidate Fisher information of the fit's free parameters, from the fit's own model.

Each candidate operating point is one recorded cycle of the fit (``epvajax.fitting``): its
residuals are the level-one lift over one period, started after ``warm_periods`` periods
from rest at the same drive, against the recording, with the fit's nuisances: a lift
sensor offset per recording (``offset``; each distinct point of a plan is its own
recording) and, per cycle, a delay of the whole response (``shift``) and a correction of
solenoid 2's lag (``lag``), which absorb the solenoid delay jitter. All candidates are the
lanes of ONE batched solve (:func:`epvajax.fitting.evaluate_full` on a
:class:`epvajax.fitting.FitModel` whose group holds every candidate), whose Jacobian is
forward mode for the physical parameters, the offset and the shift, and a central
difference for the lag, exactly as the fit builds it (docs/FITTING.md).

Information of one cycle about the free parameters theta (physical units), the nuisances
eta = (offset, shift, lag) of that cycle profiled out (the Schur complement):

    M_i = (A - B D^+ B^T) / sigma^2,   [A B; B^T D] = J_i^T J_i,  J_i = [J_theta J_eta]

with sigma the sensor noise (white, Gaussian) and J_i in mm per unit. Since the offset is
shared by the n_i cycles of a recording at one point, and the n_i cycles are alike, the
information of the recording is n_i M_i exactly (the Schur complement of n_i identical
blocks is n_i times that of one), so the information of a plan {n_i} is sum_i n_i M_i.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from epvajax import PARAM_NAMES, Drive, EpvaError, Params, check_params, fitting
from epvajax.units import BENCH_DT, MM

#: Sensor noise of the bench recordings the fit sees, m (standard deviation, white): the
#: shipped recordings' laser-sensor noise (15 um, data/README.md), which the default fit
#: of them estimates as 15.03 um (docs/RESULTS.md, fitting).
DEFAULT_SIGMA = 15e-6
#: Warm-up periods from rest (at the candidate's own drive) before the recorded cycle: one,
#: as the first cycle of a recording of ``epvajax synth`` or the shipped files
#: (``lead_periods = 1``); later cycles of a recording start from a state closer to
#: periodic, which moves the lift by micrometres (docs/FITTING.md, "Initial state") and
#: the information by less than the noise can show.
WARM_PERIODS = 1


def _candidate_group(drives: Drive, dt: float, warm_periods: int) -> fitting.Group:
    """One fitting group holding every candidate as a cycle (no measurement: zeros)."""
    period = np.asarray(drives.period, dtype=float)
    n_cyc = np.floor(period / dt + 1e-6).astype(np.int32)
    n = int(n_cyc.max())
    c = period.size
    mask = np.arange(n)[None, :] < n_cyc[:, None]
    idx = jnp.arange(c, dtype=jnp.int32)
    return fitting.Group(
        meas=jnp.zeros((c, n)), mask=jnp.asarray(mask), drive=drives, rec=idx,
        warm_drive=drives, warm_rec=idx, warm_lane=idx,
        warm_periods=jnp.full((c,), warm_periods, dtype=jnp.int32),
        n_cycle=jnp.asarray(n_cyc), n=n, dt=float(dt), n_warm=int(warm_periods),
    )


def _fit_model(params: Params, props, group, nuisance, cycle_nuisance, rtol):
    c = int(group.meas.shape[0])
    return fitting.FitModel(
        base=params, props=props, groups=(group,), n_rec=c,
        n_phys=len(_names(props)),
        nuis_index=tuple((kind, r) for r in range(c) for kind in nuisance),
        cycle_kinds=tuple(cycle_nuisance), n_cycles=c, warmup="recording", loss="l2",
        robust_scale_mm=0.05, rtol=rtol,
    )


def _names(props) -> tuple[str, ...]:
    return tuple(n for n in PARAM_NAMES if getattr(props, n).trainable)


def _phys_scale(params: Params, props, names) -> np.ndarray:
    """d(value)/d(u) of each free parameter at its value (through its bijector)."""
    out = []
    for n in names:
        b = getattr(props, n).bijector
        u = b.inverse(jnp.asarray(float(getattr(params, n))))
        out.append(float(jax.grad(b.forward)(u)))
    return np.asarray(out)


def _profiled(jac_i: np.ndarray, p: int) -> np.ndarray:
    """The Schur complement A - B D^+ B^T of J^T J over the columns after the first ``p``."""
    a = jac_i.T @ jac_i
    if a.shape[0] == p:
        return a
    aa, bb, dd = a[:p, :p], a[:p, p:], a[p:, p:]
    m = aa - bb @ np.linalg.pinv(dd, rcond=1e-12, hermitian=True) @ bb.T
    return 0.5 * (m + m.T)


def _check_free(free):
    """The free names, checked as the fit checks them (one line, prefixed ``design:``)."""
    free = tuple(free)
    if not free:
        raise EpvaError("design: the free set is empty")
    try:
        fitting.default_properties(free)
    except EpvaError as e:
        raise EpvaError(f"design: {e}") from None
    return free


def candidate_information(params: Params, drives: Drive, free, *, sigma: float = DEFAULT_SIGMA,
                          dt: float = BENCH_DT, nuisance=("offset",),
                          cycle_nuisance=("shift", "lag"), warm_periods: int = WARM_PERIODS,
                          rtol: float | None = None) -> np.ndarray:
    """The Fisher information of one recorded cycle at each candidate, (C, P, P).

    **Arguments:**

    - `params`: the parameters the information is taken at (the best guess of the truth;
      also the frozen ones).
    - `drives`: the candidates, a :class:`epvajax.Drive` with leading axis C (SI).
    - `free`: the names of the free parameters (any of :data:`epvajax.PARAM_NAMES`, as
      :class:`epvajax.fitting.FitSettings` takes them); P of them, in this order.
    - `sigma`: the sensor noise, m (standard deviation of white Gaussian noise).
    - `dt`: the sample period of the recordings, s.
    - `nuisance`, `cycle_nuisance`: the fit's nuisance kinds (as
      :class:`epvajax.fitting.FitSettings`), profiled out of each cycle's information.
    - `warm_periods`: periods from rest before the recorded cycle.
    - `rtol`: the ODE tolerance (None: the fit's default).

    **Returns:** ``M`` (C, P, P), in the free parameters' SI units (entry ``[i, a, b]`` per
    unit of parameter a times per unit of parameter b); a plan of ``n_i`` cycles at point
    i has the information ``sum_i n_i M[i]`` (module docstring).

    **Raises:** :class:`epvajax.EpvaError` for an unknown free parameter, invalid
    parameters, a non-positive `sigma`, or a candidate whose solve fails.
    """
    free = _check_free(free)
    check_params(params, "design parameters")
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise EpvaError(f"design: the noise sigma must be > 0 m, got {sigma!r}")
    for k in nuisance:
        if k not in ("offset", "supply"):
            raise EpvaError(f"design: unknown nuisance {k!r}; choose from offset, supply")
    for k in cycle_nuisance:
        if k not in fitting.CYCLE_NUISANCE_BIJECTOR:
            raise EpvaError(f"design: unknown per-cycle nuisance {k!r}; choose from shift, lag")
    props = fitting.default_properties(free, None, params)
    names = _names(props)
    group = _candidate_group(drives, dt, warm_periods)
    model = _fit_model(params, props, group, tuple(nuisance), tuple(cycle_nuisance), rtol)
    c, n, p = int(group.meas.shape[0]), group.n, len(names)
    u0 = jnp.concatenate([fitting.to_unconstrained(params, props),
                          jnp.zeros(model.n_global - p + len(cycle_nuisance) * c)])
    _, jac, _, results = fitting.evaluate_full(model, u0)
    res = np.asarray(results[0])
    if np.any(res != 0):
        k = int(np.flatnonzero(res != 0)[0])
        raise EpvaError(f"design: the level-one solve failed at candidate {k} "
                        f"(solver result {int(res[k])})")
    jac = np.asarray(jac)
    if not np.all(np.isfinite(jac)):
        raise EpvaError("design: the sensitivities are not finite")
    jac_phys = jac[:, :p] / _phys_scale(params, props, names)[None, :]
    n_nuis = len(nuisance)
    out = np.zeros((c, p, p))
    order = [names.index(f) for f in free]
    for i in range(c):
        rows = slice(i * n, (i + 1) * n)
        cols = [p + i * n_nuis + j for j in range(n_nuis)]
        cols += [model.n_global + j * c + i for j in range(len(cycle_nuisance))]
        ji = np.concatenate([jac_phys[rows], jac[rows][:, cols]], axis=1)
        m = _profiled(ji, p) / (sigma / MM) ** 2
        out[i] = m[np.ix_(order, order)]
    return out

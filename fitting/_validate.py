"""Validation of a fit on recordings it did not see: the held-out cycles simulated with the
fitted parameters through the fit's own model, and statistics of the residuals.

Every selected cycle of every held-out recording runs through the :class:`FitModel` that
:func:`build_problem` builds for it (same cycle selection, warm-up, solver and tolerances
as a fit), with every physical parameter frozen at the given values. Only the nuisance
parameters that the settings name are re-estimated, by the fit's Levenberg-Marquardt
driver on those alone: per recording the sensor ``offset`` and ``supply`` correction, per
cycle the response ``shift`` and solenoid-2 ``lag`` correction. They describe the
recording, not the actuator, so a held-out recording has its own (docs/FITTING.md,
"Validating a fit").

Residuals are ``simulated - measured`` (mm), the sign of the fit's residual vector; every
error below is simulated minus measured as well.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from epvajax import EpvaError, Params, atomic_write_text
from epvajax.units import MM, MS, PSI

from ._driver import lm_drive
from ._fit import FitSettings, build_problem
from ._model import _EVAL_JIT, evaluate_full
from ._problem import LAG_FD_STEP
from ._properties import default_properties
from ._result import FitResult, _clean

#: Timing threshold as a fraction of each measured cycle's peak lift: a cycle opens when
#: its lift first rises through this level and closes when it last falls back through it.
#: 10 % keeps the level far above the sensor noise (0.9 mm at a 9 mm lift, 60 times the
#: shipped data's 15 um) and scales with the lift, so a low-lift cycle is timed alike.
TIMING_FRACTION = 0.1
#: Level of the two-sided test of the residual variance (:func:`consistency_test`).
CONSISTENCY_LEVEL = 0.05
#: Lags of the Ljung-Box statistic (:func:`validation_statistics`).
LJUNG_BOX_LAGS = 20
#: :class:`FitSettings` fields that shape only the fit of physical parameters, as
#: :func:`validate` sets them: :func:`build_problem` needs a free set (every physical
#: parameter is frozen in the model that is evaluated), residuals are plain, no bounds.
_PHYSICAL_ONLY = {"free": ("c_f",), "loss": "l2", "bounds": None}


# Tail areas of the chi-square and F distributions (regularised incomplete gamma and beta
# functions by their series and continued fractions, modified Lentz; Numerical Recipes
# 6.2, 6.4), in plain Python: the package has no SciPy, and JAX's versions cost a second
# of compilation each for a handful of scalars. Each tail is computed directly on the side
# where it is the smaller one, so a small p-value keeps its relative accuracy (checked
# against SciPy in tests/test_validate.py).
_EPS, _TINY, _MAX_TERMS = 1e-15, 1e-300, 100_000


def _nonzero(v: float) -> float:
    return _TINY if abs(v) < _TINY else v


def _gamma_series(a: float, x: float) -> float:
    """The regularised lower incomplete gamma P(a, x) by its series (x < a + 1)."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _gamma_fraction(a: float, x: float) -> float:
    """The regularised upper incomplete gamma Q(a, x) by its continued fraction (x >= a + 1)."""
    b = x + 1.0 - a
    c, d = 1.0 / _TINY, 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = 1.0 / _nonzero(an * d + b)
        c = _nonzero(b + an / c)
        h *= d * c
        if abs(d * c - 1.0) < _EPS:
            break
    return math.exp(-x + a * math.log(x) - math.lgamma(a)) * h


def chi2_tails(x: float, dof: float) -> tuple[float, float]:
    """``(P(X <= x), P(X > x))`` of a chi-square variable with ``dof`` degrees of freedom."""
    a, h = dof / 2.0, x / 2.0
    if h <= 0.0:
        return 0.0, 1.0
    if h < a + 1.0:
        lower = _gamma_series(a, h)
        return lower, 1.0 - lower
    upper = _gamma_fraction(a, h)
    return 1.0 - upper, upper


def _beta_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function I_x(a, b)."""
    c, d = 1.0, 1.0 / _nonzero(1.0 - (a + b) * x / (a + 1.0))
    h = d
    for m in range(1, _MAX_TERMS):
        for aa in (m * (b - m) * x / ((a - 1.0 + 2 * m) * (a + 2 * m)),
                   -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 1.0 + 2 * m))):
            d = 1.0 / _nonzero(1.0 + aa * d)
            c = _nonzero(1.0 + aa / c)
            h *= d * c
        if abs(d * c - 1.0) < _EPS:
            break
    return h


def f_tails(x: float, dof1: float, dof2: float) -> tuple[float, float]:
    """``(P(F <= x), P(F > x))`` of an F variable with ``(dof1, dof2)`` degrees of freedom."""
    if x <= 0.0:
        return 0.0, 1.0
    a, b = dof1 / 2.0, dof2 / 2.0
    z = dof1 * x / (dof1 * x + dof2)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(z)
                     + b * math.log1p(-z))
    if z < (a + 1.0) / (a + b + 2.0):
        lower = front * _beta_fraction(a, b, z) / a
        return lower, 1.0 - lower
    upper = front * _beta_fraction(b, a, 1.0 - z) / b
    return 1.0 - upper, upper


@dataclasses.dataclass(frozen=True, eq=False)
class CycleTrace:
    """One validated cycle: the recording's label, the cycle's index in the recording, the
    recording's time of each sample (s), the measured and the simulated lift (m; the
    simulated one with the re-estimated nuisances applied)."""

    recording: str
    cycle: int
    t: np.ndarray
    measured: np.ndarray
    simulated: np.ndarray

    @property
    def residual_mm(self) -> np.ndarray:
        """Simulated minus measured lift, mm."""
        return (self.simulated - self.measured) / MM

    @property
    def dt(self) -> float:
        """The sample period, s."""
        return float(np.median(np.diff(self.t))) if self.t.size > 1 else float("nan")


def crossing_times(t, lift, level) -> tuple[float, float]:
    """``(opening, closing)`` times (units of ``t``) of one cycle at ``level``: the first
    upward crossing, and the last downward crossing after it, each interpolated linearly
    between the two samples around it; NaN where there is none."""
    t, x = np.asarray(t, dtype=float), np.asarray(lift, dtype=float)
    above = x >= level
    up = np.flatnonzero(~above[:-1] & above[1:])
    if up.size == 0:
        return float("nan"), float("nan")
    i = int(up[0])
    t_open = t[i] + (level - x[i]) / (x[i + 1] - x[i]) * (t[i + 1] - t[i])
    down = np.flatnonzero(above[:-1] & ~above[1:])
    down = down[down > i]
    if down.size == 0:
        return float(t_open), float("nan")
    j = int(down[-1])
    t_close = t[j] + (x[j] - level) / (x[j] - x[j + 1]) * (t[j + 1] - t[j])
    return float(t_open), float(t_close)


def cycle_errors(trace: CycleTrace, timing_fraction: float = TIMING_FRACTION) -> dict:
    """One cycle's errors, simulated minus measured: ``rmse_mm``, ``peak_error_mm`` (the
    largest sample of each), ``opening_error_ms`` and ``closing_error_ms`` (crossings of
    ``timing_fraction`` x the measured peak, the same level for both traces,
    :func:`crossing_times`; NaN where either trace has no such crossing)."""
    level = timing_fraction * float(np.max(trace.measured))
    om, cm = crossing_times(trace.t, trace.measured, level)
    os_, cs = crossing_times(trace.t, trace.simulated, level)
    r = trace.residual_mm
    return dict(
        rmse_mm=float(np.sqrt(np.mean(r**2))),
        peak_error_mm=float(np.max(trace.simulated) - np.max(trace.measured)) / MM,
        opening_error_ms=(os_ - om) / MS,
        closing_error_ms=(cs - cm) / MS,
    )


def residual_autocorrelation(residuals, max_lag: int) -> np.ndarray:
    """The autocorrelation ``rho_0..rho_max_lag`` of residual segments (a list of 1-D
    arrays, one per cycle), pooled: products are taken within a segment only (cycles are
    separate experiments), about the pooled mean, and summed over the segments before
    dividing by the pooled sum of squares (``rho_0 = 1``)."""
    segs = [np.asarray(r, dtype=float) for r in residuals]
    mean = float(np.mean(np.concatenate(segs)))
    acc = np.zeros(max_lag + 1)
    for r in segs:
        d = r - mean
        m = min(max_lag, d.size - 1)
        size = 1 << int(2 * d.size - 1).bit_length()
        f = np.fft.rfft(d, size)
        acc[: m + 1] += np.fft.irfft(f * np.conj(f), size)[: m + 1]
    if acc[0] <= 0:
        return np.full(max_lag + 1, np.nan)
    return acc / acc[0]


def ljung_box(rho, n: int, lags: int) -> tuple[float, float]:
    """The Ljung-Box statistic ``Q = n (n + 2) sum_{k=1..h} rho_k^2 / (n - k)`` over
    ``h = lags`` lags of ``n`` samples, and its p-value against chi-square(h) (white
    residuals: Q small, p large)."""
    k = np.arange(1, lags + 1)
    q = float(n * (n + 2) * np.sum(np.asarray(rho)[1 : lags + 1] ** 2 / (n - k)))
    return q, chi2_tails(q, lags)[1]


def effective_samples(n: int, rho1: float) -> float:
    """The effective number of samples of a residual variance, ``n (1 - rho1^2) / (1 +
    rho1^2)``: the variance of the sample variance of an AR(1) series of lag-1
    autocorrelation ``rho1`` is that of white noise of this many samples."""
    r2 = float(rho1) ** 2 if math.isfinite(rho1) else 0.0
    return n * (1.0 - r2) / (1.0 + r2)


def _two_sided(lower: float, upper: float) -> float:
    """The two-sided p-value of a statistic with these lower and upper tail areas."""
    return min(1.0, 2.0 * min(lower, upper))


def consistency_test(ssr_mm2: float, n: int, n_nuisance: int, rho1: float,
                     sigma_mm: float | None, level: float = CONSISTENCY_LEVEL,
                     sigma_dof: float | None = None) -> dict:
    """Whether residuals are consistent with a noise level ``sigma_mm``.

    Two-sided test of the residual variance ``s^2 = SSR / (n - P)`` (``P = n_nuisance``
    re-estimated) against ``sigma^2``, on ``nu = (n - P) N_eff / n`` degrees of freedom
    (``N_eff`` from :func:`effective_samples`: autocorrelated residuals carry less
    information about their variance). With ``sigma_dof`` (the degrees of freedom of the
    noise estimate itself, e.g. a fit's, reduced by its own autocorrelation) the F test:
    ``F = s^2 / sigma^2`` is F(nu, sigma_dof) distributed when both are estimates of one
    noise variance; without, ``sigma`` is taken as exact and ``T = nu s^2 / sigma^2`` is
    chi-square(nu) (the limit of large ``sigma_dof``). ``p = 2 min(P(below), P(above))``;
    consistent when ``p >= level``.

    **Returns:** a dict of ``effective_samples``, ``rmse_ratio`` (``s / sigma``), ``test``
    (``"F"`` or ``"chi-square"``), ``statistic`` (F or T), ``dof`` (nu), ``noise_dof``,
    ``p_value``, ``consistent`` and ``verdict`` (``"consistent"``, ``"above the noise"``
    or ``"below the noise"``); None where there is no ``sigma`` or no degree of freedom.
    """
    dof = n - n_nuisance
    neff = effective_samples(n, rho1)
    out = dict(effective_samples=neff, rmse_ratio=None, test=None, statistic=None, dof=None,
               noise_dof=sigma_dof, p_value=None, consistent=None, verdict=None)
    if sigma_mm is None or dof < 1 or n < 1:
        return out
    nu = dof * neff / n
    ratio = ssr_mm2 / dof / sigma_mm**2
    if sigma_dof is None:
        stat, test = nu * ratio, "chi-square"
        p = _two_sided(*chi2_tails(stat, nu))
    else:
        stat, test = ratio, "F"
        p = _two_sided(*f_tails(ratio, nu, float(sigma_dof)))
    ok = bool(p >= level)
    out.update(rmse_ratio=math.sqrt(ratio), test=test, statistic=stat, dof=nu, p_value=p,
               consistent=ok,
               verdict="consistent" if ok else ("above" if ratio > 1 else "below")
               + " the noise")
    return out


@dataclasses.dataclass(frozen=True)
class ValidationStats:
    """Statistics of the residuals of a set of validated cycles (one recording, or all).

    Lift errors in mm, timing errors in ms, each simulated minus measured. ``*_error_*``
    are means over the cycles (``*_max`` the largest magnitude); timing errors at the
    crossings of :data:`TIMING_FRACTION` of each measured peak, ``timing_undefined``
    counting the cycles where a crossing is missing. The autocorrelation is pooled within
    cycles (:func:`residual_autocorrelation`): its lag 1, the Ljung-Box statistic over
    ``ljung_box_lags`` lags with its p-value, and the first lag at which it falls below
    1/e (None if it does not within half the shortest cycle). The consistency test is
    :func:`consistency_test` against ``noise_sigma_mm``.
    """

    n_cycles: int
    n_samples: int
    n_nuisance: int
    rmse_mm: float
    mean_mm: float
    max_abs_mm: float
    peak_error_mm: float
    peak_error_max_mm: float
    opening_error_ms: float
    opening_error_max_ms: float
    closing_error_ms: float
    closing_error_max_ms: float
    timing_undefined: int
    lag1_autocorrelation: float
    ljung_box_q: float
    ljung_box_lags: int
    ljung_box_p: float
    decorrelation_lag_samples: int | None
    decorrelation_lag_ms: float | None
    noise_sigma_mm: float | None
    effective_samples: float
    rmse_ratio: float | None
    test: str | None
    statistic: float | None
    dof: float | None
    noise_dof: float | None
    p_value: float | None
    consistent: bool | None
    verdict: str | None

    def as_dict(self) -> dict:
        """The fields as a JSON-ready dict (NaN as None)."""
        return _clean(dataclasses.asdict(self))


def _mean_max(values) -> tuple[float, float]:
    """The mean and the largest magnitude of the finite ``values`` (NaN if none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(v)), float(np.max(np.abs(v)))


def _decorrelation(rho, dts) -> tuple[int | None, float | None]:
    """The first lag >= 1 with ``rho < 1/e``, in samples and (one sample period) ms."""
    below = np.flatnonzero(np.asarray(rho)[1:] < math.exp(-1.0))
    if below.size == 0:
        return None, None
    lag = int(below[0]) + 1
    same_dt = np.allclose(dts, dts[0], rtol=1e-6)
    return lag, (lag * dts[0] / MS if same_dt else None)


def validation_statistics(traces, noise_sigma: float | None = None, n_nuisance: int = 0, *,
                          noise_dof: float | None = None,
                          timing_fraction: float = TIMING_FRACTION,
                          level: float = CONSISTENCY_LEVEL) -> ValidationStats:
    """The :class:`ValidationStats` of validated cycles.

    **Arguments:** `traces` a list of :class:`CycleTrace`; `noise_sigma` the noise level
    to test against, m (None: no test); `n_nuisance` the parameters re-estimated on these
    cycles (degrees of freedom taken); `noise_dof`, `timing_fraction`, `level` as
    :func:`validate`.
    """
    if not traces:
        raise EpvaError("validation statistics need at least one cycle")
    res = [tr.residual_mm for tr in traces]
    r = np.concatenate(res)
    n = int(r.size)
    errs = [cycle_errors(tr, timing_fraction) for tr in traces]
    pk = _mean_max([e["peak_error_mm"] for e in errs])
    op = _mean_max([e["opening_error_ms"] for e in errs])
    cl = _mean_max([e["closing_error_ms"] for e in errs])
    undefined = sum(1 for e in errs
                    if not (math.isfinite(e["opening_error_ms"])
                            and math.isfinite(e["closing_error_ms"])))
    shortest = min(x.size for x in res)
    max_lag = max(shortest // 2, min(LJUNG_BOX_LAGS, shortest - 1), 1)
    rho = residual_autocorrelation(res, max_lag)
    lags = max(1, min(LJUNG_BOX_LAGS, shortest - 1))
    q, q_p = ljung_box(rho, n, lags)
    dec, dec_ms = _decorrelation(rho, [tr.dt for tr in traces])
    sigma_mm = None if noise_sigma is None else float(noise_sigma) / MM
    test = consistency_test(float(np.sum(r**2)), n, n_nuisance, float(rho[1]), sigma_mm, level,
                            noise_dof)
    return ValidationStats(
        n_cycles=len(traces), n_samples=n, n_nuisance=int(n_nuisance),
        rmse_mm=float(np.sqrt(np.mean(r**2))), mean_mm=float(np.mean(r)),
        max_abs_mm=float(np.max(np.abs(r))),
        peak_error_mm=pk[0], peak_error_max_mm=pk[1],
        opening_error_ms=op[0], opening_error_max_ms=op[1],
        closing_error_ms=cl[0], closing_error_max_ms=cl[1], timing_undefined=undefined,
        lag1_autocorrelation=float(rho[1]), ljung_box_q=q, ljung_box_lags=lags,
        ljung_box_p=q_p, decorrelation_lag_samples=dec, decorrelation_lag_ms=dec_ms,
        noise_sigma_mm=sigma_mm, **test,
    )


#: What the report's statistics mean (written into :meth:`ValidationReport.to_json`).
DEFINITIONS = {
    "residual": "simulated - measured lift, mm, every observed sample of the validated cycles",
    "peak_error_mm": "max(simulated) - max(measured) per cycle, mean over cycles",
    "timing": "opening: first upward crossing, closing: last downward crossing, of "
              "timing_fraction x the cycle's measured peak lift (same level for both "
              "traces, linear interpolation); error simulated - measured, ms",
    "autocorrelation": "pooled within cycles about the mean; ljung_box_q over "
                       "ljung_box_lags lags against chi-square(lags); decorrelation lag: "
                       "first lag below 1/e",
    "test": "two-sided test of s^2 = SSR / (N - P) against sigma^2 on nu = (N - P) N_eff / N "
            "degrees of freedom, N_eff = N (1 - rho1^2) / (1 + rho1^2), P the nuisances "
            "re-estimated: F = s^2 / sigma^2 against F(nu, noise_dof) where the noise "
            "estimate has noise_dof degrees of freedom, else T = nu s^2 / sigma^2 against "
            "chi-square(nu); consistent when p >= level",
}


@dataclasses.dataclass(eq=False)
class ValidationReport:
    """What :func:`validate` returns.

    ``overall`` and ``recordings`` (by label) are :class:`ValidationStats`; ``cycles``
    lists per cycle its errors (:func:`cycle_errors`) and re-estimated ``shift_ms`` /
    ``lag_ms``; ``traces`` the :class:`CycleTrace` of every validated cycle; ``nuisance``
    the kinds re-estimated and the per-recording values (offset mm, supply psi, mean shift
    and lag ms); ``estimate`` the nuisance fit's convergence (None when none was
    re-estimated); ``warnings`` plain sentences.
    """

    overall: ValidationStats
    recordings: dict
    cycles: list
    traces: tuple
    nuisance: dict
    estimate: dict | None
    sources: dict
    operating_points: dict
    noise_sigma_mm: float | None
    noise_dof: float | None
    level: float
    timing_fraction: float
    warnings: list

    @property
    def consistent(self) -> bool | None:
        """The overall verdict of the consistency test (None without a noise estimate)."""
        return self.overall.consistent

    @property
    def rmse_mm(self) -> float:
        """The RMSE over every validated sample, mm."""
        return self.overall.rmse_mm

    def to_json(self) -> dict:
        """The JSON document of ``epvajax validate --json``."""
        recs = {}
        for label, st in self.recordings.items():
            recs[label] = dict(st.as_dict(), source=self.sources[label],
                               op=self.operating_points[label],
                               cycles=[c for c in self.cycles if c["recording"] == label])
        return _clean(dict(
            consistent=self.consistent, overall=self.overall.as_dict(), recordings=recs,
            nuisance=self.nuisance, estimate=self.estimate, noise_sigma_mm=self.noise_sigma_mm,
            noise_dof=self.noise_dof, level=self.level, timing_fraction=self.timing_fraction,
            definitions=DEFINITIONS, warnings=list(self.warnings),
        ))

    def residuals_csv(self) -> str:
        """Every validated sample as CSV text: ``recording, cycle, time_s, measured_mm,
        simulated_mm, residual_mm`` (residual = simulated - measured)."""
        lines = ["recording,cycle,time_s,measured_mm,simulated_mm,residual_mm"]
        for tr in self.traces:
            label = tr.recording.replace('"', '""')
            label = f'"{label}"' if any(ch in label for ch in ',"\n') else label
            for t, m, s in zip(tr.t, tr.measured / MM, tr.simulated / MM):
                lines.append(f"{label},{tr.cycle},{t:.9g},{m:.6f},{s:.6f},{s - m:.6f}")
        return "\n".join(lines) + "\n"

    def write_residuals_csv(self, path) -> None:
        """Write :meth:`residuals_csv` atomically."""
        atomic_write_text(str(path), self.residuals_csv())


def _nuisance_full(m, u):
    """:meth:`FitModel.evaluate_jacobian` of a model whose nuisances act on the solve's
    output only (offset, shift, a central-difference lag): one primal solve (the lag
    variants as lanes), the Jacobian from the post-processing; no forward-mode solve to
    compile."""
    fd = m.uses_lag_fd
    lifts, results = m._raw_lifts(u, fd)
    tangents = m._ad_tangents(u)

    def post(v):
        return m._post(v, lifts)

    rv, blocks = post(u)
    if tangents.shape[0]:
        _, cols, _ = jax.vmap(lambda t: jax.jvp(post, (u,), (t,), has_aux=True),
                              out_axes=(None, 0, None))(tangents)
    else:
        cols = jnp.zeros((0,) + rv.shape, rv.dtype)
    lag_col = (rv[1] - rv[2]) / (2.0 * LAG_FD_STEP) if fd else None
    results = [jnp.max(x, axis=0) for x in results]
    return rv[0], m.assemble(cols[:, 0], lag_col), blocks, results


_NUISANCE_FULL_JIT = eqx.filter_jit(_nuisance_full)
#: :meth:`FitModel.split` as one compiled program (its eager ops compile one by one)
_SPLIT_JIT = eqx.filter_jit(lambda m, u: m.split(u))


def _memo_program(model):
    """``u -> (r, J, blocks, results)`` of the nuisance-only ``model``, remembering the
    last point (the driver's final point is asked for again)."""
    program = evaluate_full if model._solve_tangents() else _NUISANCE_FULL_JIT
    last = []

    def full(v):
        if last and np.array_equal(last[0], np.asarray(v)):
            return last[1]
        out = program(model, v)
        last[:] = [np.asarray(v), out]
        return out

    return full


def _estimate_nuisances(model, u0, s: FitSettings):
    """The re-estimated nuisances ``u``, the estimate's convergence (None if there was
    nothing to estimate), and the residual blocks and solver results at ``u``."""
    if u0.shape[0] == 0:
        _, blocks, results = _EVAL_JIT(model, u0)
        return u0, None, blocks, results
    full = _memo_program(model)
    n_obs = int(sum(int(np.asarray(g.mask).sum()) for g in model.groups))
    drive = lm_drive(full, lambda v: full(v)[0], u0, s, n_obs, lambda *a: None)
    _, _, blocks, results = full(drive.u)
    est = dict(converged=bool(drive.converged), reason=drive.reason,
               iterations=int(drive.iterations))
    return drive.u, est, blocks, results


def _traces(model, blocks, sels) -> list[tuple[CycleTrace, int, int]]:
    """``(trace, global cycle index, recording index)`` of every validated cycle, in the
    order of the recordings and their selected cycles."""
    taken = [0] * len(sels)
    slices = [sel.recording.cycle_slices() for sel in sels]
    out, c0 = [], 0
    for g, b in zip(model.groups, blocks):
        b, meas, mask = np.asarray(b), np.asarray(g.meas), np.asarray(g.mask)
        for c, r in enumerate(np.asarray(g.rec).tolist()):
            sel = sels[r]
            k = sel.cycles[taken[r]]
            taken[r] += 1
            mk = mask[c]
            t = sel.recording.t[slices[r][k]][: g.n][: int(mk.sum())]
            out.append((CycleTrace(sel.label, int(k), t, meas[c][mk],
                                   meas[c][mk] + b[c][mk] * MM), c0 + c, r))
        c0 += b.shape[0]
    out.sort(key=lambda x: (x[2], sels[x[2]].cycles.index(x[0].cycle)))
    return out


def _nuisance_table(model, u, s, sels, items) -> tuple[dict, dict]:
    """The re-estimated nuisances per recording, and per global cycle ``(shift_ms,
    lag_ms)`` (0 where not re-estimated)."""
    _, off, dp, per_cycle = _SPLIT_JIT(model, u)
    shift, lag = np.asarray(per_cycle["shift"]) / MS, np.asarray(per_cycle["lag"]) / MS
    per_rec = {}
    for r, sel in enumerate(sels):
        gidx = [gi for _, gi, rr in items if rr == r]
        d = {}
        if "offset" in s.nuisance:
            d["offset_mm"] = float(off[r]) / MM
        if "supply" in s.nuisance:
            d["supply_psi"] = float(dp[r]) / PSI
        if "shift" in s.cycle_nuisance:
            d["shift_mean_ms"] = float(np.mean(shift[gidx]))
        if "lag" in s.cycle_nuisance:
            d["lag_mean_ms"] = float(np.mean(lag[gidx]))
        per_rec[sel.label] = d
    kinds = dict(recording=list(s.nuisance), cycle=list(s.cycle_nuisance))
    return dict(estimated=kinds, per_recording=per_rec), {
        gi: (float(shift[gi]), float(lag[gi])) for _, gi, _ in items}


def _from_result(params, settings, noise_sigma, noise_dof):
    """``(params, settings, noise_sigma, noise_dof)`` with a :class:`FitResult` in place of
    ``params`` unpacked: its parameters, its settings, its noise estimate and that
    estimate's degrees of freedom (its ``dof`` reduced by its residuals' lag-1
    autocorrelation, :func:`effective_samples`)."""
    if isinstance(params, FitResult):
        if settings is None:
            kw = {k: tuple(v) if isinstance(v, list) else v for k, v in params.settings.items()}
            settings = FitSettings(**kw)
        st = params.residual_stats
        if noise_sigma is None:
            noise_sigma = float(st["sigma_mm"]) * MM
            if noise_dof is None:
                noise_dof = effective_samples(st["dof"], st["lag1_autocorrelation"])
        params = params.params
    if not isinstance(params, Params):
        raise EpvaError(f"validate needs the fitted parameters (an epvajax.Params or a "
                        f"FitResult), got {type(params).__name__}")
    return params, settings, noise_sigma, noise_dof


def _check_options(noise_sigma, noise_dof, timing_fraction, level):
    """One-line errors for a noise level, its degrees of freedom, the timing fraction or
    the test level out of range."""
    if noise_sigma is not None and not (math.isfinite(noise_sigma) and noise_sigma > 0):
        raise EpvaError(f"noise_sigma must be a finite value > 0 m, got {noise_sigma!r}")
    if noise_dof is not None and not (math.isfinite(noise_dof) and noise_dof > 0):
        raise EpvaError(f"noise_dof must be a finite value > 0, got {noise_dof!r}")
    if not (0.0 < timing_fraction < 1.0):
        raise EpvaError(f"timing_fraction must be in (0, 1), got {timing_fraction!r}")
    if not (0.0 < level < 1.0):
        raise EpvaError(f"the test level must be in (0, 1), got {level!r}")


def validate(recordings, params, settings: FitSettings | None = None, *,
             noise_sigma: float | None = None, noise_dof: float | None = None,
             labels: list[str] | None = None,
             timing_fraction: float = TIMING_FRACTION, level: float = CONSISTENCY_LEVEL,
             lift_fn=None) -> ValidationReport:
    """Validate fitted parameters on held-out recordings.

    Simulates each selected cycle of each recording through the fit's model
    (:func:`build_problem`, :class:`FitModel`) with every physical parameter frozen at
    `params`, re-estimating the nuisances ``settings.nuisance`` (per recording) and
    ``settings.cycle_nuisance`` (per cycle) and nothing else, and compares the simulated
    with the measured lift (:func:`validation_statistics`, per recording and over all).

    **Arguments:**

    - `recordings`: the held-out :class:`epvajax.bench.Recording` list.
    - `params`: the fitted :class:`epvajax.Params`, or a :class:`FitResult` (then its
      settings and noise estimate are the defaults of `settings` and `noise_sigma`).
    - `settings`: a :class:`FitSettings`: the nuisances to re-estimate, the cycles per
      recording (``max_cycles``), warm-up, ODE tolerance, LM tolerances; ``free``,
      ``bounds`` and ``loss`` are ignored (nothing physical is fitted; residuals are
      plain). Default
      ``FitSettings()``: the nuisances a default fit estimates (offset, shift, lag), the
      ones the fit's noise estimate was made with.
    - `noise_sigma`: the fit's noise estimate, m (``residual_stats["sigma_mm"]`` x 1e-3);
      None: no consistency test.
    - `noise_dof`: the degrees of freedom of that estimate (a fit's ``dof`` reduced by its
      residuals' autocorrelation, :func:`effective_samples`): the F test of
      :func:`consistency_test`; None: `noise_sigma` taken as exact (chi-square).
    - `labels`: a name per recording (default the file names).
    - `timing_fraction`: the timing threshold, a fraction of each measured peak.
    - `level`: the level of the two-sided consistency test.
    - `lift_fn`: the model behind the residuals (``FitModel.lift_fn``; default the
      level-one solve).

    **Returns:** a :class:`ValidationReport`.

    **Raises:** :class:`epvajax.EpvaError` on invalid arguments or settings, a recording
    without a complete cycle, or a solve that fails at `params`.
    """
    params, settings, noise_sigma, noise_dof = _from_result(params, settings, noise_sigma,
                                                            noise_dof)
    _check_options(noise_sigma, noise_dof, timing_fraction, level)
    s = settings or FitSettings()
    fields = {f.name for f in dataclasses.fields(s)}
    s = dataclasses.replace(s, **{k: v for k, v in _PHYSICAL_ONLY.items() if k in fields})
    problem = build_problem(list(recordings), params, s, labels=labels)
    model = dataclasses.replace(problem.model, props=default_properties(()), n_phys=0)
    if lift_fn is not None:
        model = dataclasses.replace(model, lift_fn=lift_fn)
    u, estimate, blocks, results = _estimate_nuisances(
        model, problem.u0[problem.model.n_phys:], s)
    if any(np.any(np.asarray(x) != 0) for x in results):
        raise EpvaError("the model solve failed at the given parameters on a validated "
                        "cycle (it ran out of ODE steps)")
    sels = problem.selections
    items = _traces(model, blocks, sels)
    nuisance, per_cycle = _nuisance_table(model, u, s, sels, items)
    opts = dict(noise_dof=noise_dof, timing_fraction=timing_fraction, level=level)
    recs, cycles = _per_recording(items, sels, s, per_cycle, noise_sigma, opts)
    overall = validation_statistics([it[0] for it in items], noise_sigma, int(u.shape[0]),
                                    **opts)
    return ValidationReport(
        overall=overall, recordings=recs, cycles=cycles, traces=tuple(it[0] for it in items),
        nuisance=nuisance, estimate=estimate,
        sources={sel.label: sel.recording.source for sel in sels},
        operating_points={sel.label: sel.recording.op.as_dict() for sel in sels},
        noise_sigma_mm=None if noise_sigma is None else noise_sigma / MM, noise_dof=noise_dof,
        level=level, timing_fraction=timing_fraction,
        warnings=_warnings(estimate, noise_sigma, overall),
    )


def _per_recording(items, sels, s, per_cycle, noise_sigma, opts) -> tuple[dict, list]:
    """The :class:`ValidationStats` of each recording (its own nuisances taken off its
    degrees of freedom) and the per-cycle table (errors, re-estimated shift and lag)."""
    recs, cycles = {}, []
    for r, sel in enumerate(sels):
        mine = [it for it in items if it[2] == r]
        n_nuis = len(s.nuisance) + len(s.cycle_nuisance) * len(mine)
        recs[sel.label] = validation_statistics([it[0] for it in mine], noise_sigma, n_nuis,
                                                **opts)
        for tr, gi, _ in mine:
            cycles.append(dict(recording=sel.label, cycle=tr.cycle,
                               **cycle_errors(tr, opts["timing_fraction"]),
                               shift_ms=per_cycle[gi][0], lag_ms=per_cycle[gi][1]))
    return recs, cycles


def _warnings(estimate, noise_sigma, overall) -> list[str]:
    """Plain warnings: no noise estimate, a nuisance estimate that did not converge,
    cycles without a timing crossing."""
    out = []
    if noise_sigma is None:
        out.append("no noise estimate given: the consistency test was not made")
    if estimate is not None and not estimate["converged"]:
        out.append(f"the nuisance estimate did not converge ({estimate['reason']}) in "
                   f"{estimate['iterations']} iterations")
    if overall.timing_undefined:
        out.append(f"{overall.timing_undefined} cycle(s) have no opening or closing "
                   "crossing in the measured or simulated lift: their timing errors are "
                   "left out")
    return out

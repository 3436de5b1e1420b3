"""Statistics of validation residuals: the timing and peak errors of each cycle, the
residual autocorrelation and the test of the residual variance against a noise level.

Residuals are ``simulated - measured`` (mm); every error is simulated minus measured.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from epvajax import EpvaError
from epvajax.units import MM, MS

from ._result import _clean
from ._tails import chi2_tails, f_tails

#: Timing threshold as a fraction of each measured cycle's peak lift: a cycle opens when
#: its lift first rises through this level and closes when it last falls back through it.
#: 10 % keeps the level far above the sensor noise (0.9 mm at a 9 mm lift, 60 times the
#: shipped data's 15 um) and scales with the lift, so a low-lift cycle is timed alike.
TIMING_FRACTION = 0.1
#: Level of the two-sided test of the residual variance (:func:`consistency_test`).
CONSISTENCY_LEVEL = 0.05
#: Lags of the Ljung-Box statistic (:func:`validation_statistics`).
LJUNG_BOX_LAGS = 20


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

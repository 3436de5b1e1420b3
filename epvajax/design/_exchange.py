"""D-optimal exact designs: greedy addition, then Fedorov exchange, on given information
matrices.

A plan puts ``n_i`` cycles (whole numbers, sum ``K``) at candidate ``i``; its information
is ``M(n) = sum_i n_i M_i`` and its D-criterion ``log det M(n)`` (the volume of the
confidence ellipsoid of the estimate is proportional to ``det M(n)^(-1/2)``). The exchange
algorithm (Fedorov 1972, *Theory of Optimal Experiments*, ch. 3; Atkinson, Donev & Tobias
2007, *Optimum Experimental Designs*, ch. 12): start from the greedy plan (each of the K
cycles in turn where it raises the criterion most, from a small ridge so that the first
P picks are defined), then repeatedly move the one cycle whose move from a support point j
to a candidate i raises the criterion most, until no move raises it by more than ``tol``.
The result is a local optimum over single-cycle exchanges; for the approximate
(continuous-weight) problem the general equivalence theorem bounds how far it is from the
global one (:func:`d_efficiency_bound`).
"""

from __future__ import annotations

import numpy as np

from epvajax import EpvaError

#: Ridge of the greedy start, relative to the mean diagonal of the scaled information: it
#: only orders the first P picks (before the plan's information is nonsingular) and is
#: removed before the exchange.
RIDGE = 1e-9
#: Smallest gain of log det accepted by an exchange step (a relative volume change of 1e-9).
EXCHANGE_TOL = 1e-9
#: Most exchange steps (each moves one cycle).
MAX_EXCHANGES = 10_000


def _checked(info, budget):
    m = np.asarray(info, dtype=float)
    if m.ndim != 3 or m.shape[1] != m.shape[2] or m.shape[0] < 1:
        raise EpvaError(f"design: information matrices must be (C, P, P), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise EpvaError("design: the information matrices are not finite")
    p = m.shape[1]
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < p:
        raise EpvaError(f"design: the budget must be a whole number of cycles >= {p} "
                        f"(the number of free parameters), got {budget!r}")
    return 0.5 * (m + np.swapaxes(m, 1, 2)), int(budget)


def _scaled(m: np.ndarray) -> np.ndarray:
    """``S M_i S`` with ``S = diag(mean_i M_i)^(-1/2)``: same optimum (log det moves by a
    constant), entries of order one, so a ridge and a tolerance mean the same for every
    parameter's units."""
    d = np.mean(np.diagonal(m, axis1=1, axis2=2), axis=0)
    if np.any(d <= 0):
        k = int(np.flatnonzero(d <= 0)[0])
        raise EpvaError(f"design: no candidate carries information about free parameter "
                        f"#{k + 1}: it is not identifiable on this grid")
    s = 1.0 / np.sqrt(d)
    return m * s[None, :, None] * s[None, None, :]


def logdet(total) -> float:
    """``log det`` of a symmetric matrix, ``-inf`` where it is not positive definite."""
    sign, val = np.linalg.slogdet(np.asarray(total, dtype=float))
    return float(val) if sign > 0 else -np.inf


def _batch_logdet(ms) -> np.ndarray:
    sign, val = np.linalg.slogdet(ms)
    return np.where(sign > 0, val, -np.inf)


def greedy_counts(info, budget: int) -> np.ndarray:
    """The greedy plan: ``budget`` cycles added one at a time, each where it raises
    ``log det`` most (from a ridge of :data:`RIDGE`). **Returns:** counts (C,) int."""
    m, k = _checked(info, budget)
    m = _scaled(m)
    total = RIDGE * np.eye(m.shape[1])
    counts = np.zeros(m.shape[0], dtype=int)
    for _ in range(k):
        i = int(np.argmax(_batch_logdet(total[None] + m)))
        counts[i] += 1
        total = total + m[i]
    return counts


def exchange(info, counts, *, tol: float = EXCHANGE_TOL,
             max_steps: int = MAX_EXCHANGES) -> tuple[np.ndarray, int]:
    """Fedorov exchange from the plan ``counts``: move one cycle at a time from a support
    point to the candidate where the move raises ``log det`` most, while it raises it by
    more than ``tol``. **Returns:** ``(counts (C,) int, number of moves)``."""
    counts = np.asarray(counts, dtype=int).copy()
    m, _ = _checked(info, max(int(counts.sum()), np.asarray(info).shape[1]))
    m = _scaled(m)
    total = np.einsum("i,ijk->jk", counts, m)
    best = logdet(total)
    for step in range(max_steps):
        support = np.flatnonzero(counts > 0)
        trial = total[None, None] - m[support][:, None] + m[None, :]  # (S, C, P, P)
        vals = _batch_logdet(trial)
        j, i = np.unravel_index(int(np.argmax(vals)), vals.shape)
        if not vals[j, i] > best + tol:
            return counts, step
        counts[support[j]] -= 1
        counts[i] += 1
        total = trial[j, i]
        best = float(vals[j, i])
    return counts, max_steps


def d_optimal_counts(info, budget: int) -> np.ndarray:
    """The D-optimal exact plan of ``budget`` cycles over the candidates of ``info``:
    greedy addition (:func:`greedy_counts`) then Fedorov exchange (:func:`exchange`).

    **Arguments:** `info` the information matrix of one cycle at each candidate (C, P, P);
    `budget` the number of cycles K (>= P; a candidate may be chosen more than once).

    **Returns:** counts (C,) of whole numbers summing to K.

    **Raises:** :class:`epvajax.EpvaError` if K < P, the matrices are malformed, or no plan
    on these candidates has a nonsingular information (a free parameter or a combination
    of them that no candidate identifies).
    """
    counts, _ = exchange(info, greedy_counts(info, budget))
    if not np.isfinite(logdet(np.einsum("i,ijk->jk", counts, _scaled(_checked(info, budget)[0])))):
        raise EpvaError("design: no plan on these candidates identifies every free parameter "
                        "(the information stays singular)")
    return counts


def d_efficiency_bound(info, counts) -> float:
    """A lower bound on the D-efficiency of ``counts`` against the best approximate
    (continuous-weight) design: ``P / max_i tr(M(w)^-1 M_i)`` with ``w = counts / K``
    (general equivalence theorem, Kiefer & Wolfowitz 1960; Atkinson et al. 2007, Sec. 11.2).
    1 means the plan's weights are D-optimal among all weights on these candidates."""
    m, _ = _checked(info, max(int(np.sum(counts)), np.asarray(info).shape[1]))
    w = np.asarray(counts, dtype=float) / float(np.sum(counts))
    total = np.einsum("i,ijk->jk", w, m)
    inv = np.linalg.inv(total)
    d = np.einsum("jk,ikj->i", inv, m)
    return float(m.shape[1] / np.max(d))

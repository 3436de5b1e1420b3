"""A derivative-free baseline on the same cost: CMA-ES (the ``cma`` package, extra
``compare``) in the same log space, with its cost against wall time."""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError


def cma_tune(value, theta0: dict, *, wall_s: float, sigma0: float = 0.3, popsize=None,
             seed: int = 0) -> dict:
    """Minimise ``value(theta)`` by CMA-ES from ``theta0`` for about ``wall_s`` seconds.

    **Arguments:** `value` ``theta -> cost`` (jitted by the caller; the same batch and
    common random numbers as the gradient tuning); `theta0` the start ``{name: log
    value}``; `wall_s` the time budget (s; the generation running at the limit finishes);
    `sigma0` the initial step in log space; `popsize` (None: cma's default); `seed`
    cma's own seed.

    **Returns:** a dict: ``best`` (theta), ``best_cost``, ``history`` (best cost so far
    after each evaluation), ``wall_s`` (after each evaluation), ``evaluations``,
    ``improvements`` (each new best: ``wall_s``, ``cost``, ``theta`` as floats; the best
    point at any earlier time, to compare at a shorter budget).
    """
    try:
        import cma
    except ModuleNotFoundError:  # pragma: no cover - the extra
        raise EpvaError("cma_tune needs the 'cma' package (pip install 'epvajax[compare]')"
                        ) from None
    names = list(theta0)
    x0 = np.array([float(theta0[k]) for k in names])
    opts = {"seed": seed + 1, "verbose": -9}
    if popsize:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
    to_theta = lambda x: {k: jnp.float64(v) for k, v in zip(names, x)}  # noqa: E731
    best, best_cost = dict(theta0), float(value(theta0))
    hist, wall = [best_cost], [0.0]
    imp = [dict(wall_s=0.0, cost=best_cost, theta={k: float(v) for k, v in theta0.items()})]
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < wall_s and not es.stop():
        xs = es.ask()
        fs = []
        for x in xs:
            c = float(value(to_theta(x)))
            c = c if np.isfinite(c) else 1e30
            fs.append(c)
            hist.append(min(c, best_cost))
            wall.append(time.perf_counter() - t0)
            if c < best_cost:
                best, best_cost = to_theta(x), c
                imp.append(dict(wall_s=wall[-1], cost=c,
                                theta={k: float(v) for k, v in zip(names, x)}))
        es.tell(xs, fs)
    return dict(best=best, best_cost=best_cost, history=np.asarray(hist),
                wall_s=np.asarray(wall), evaluations=len(hist) - 1, improvements=imp)

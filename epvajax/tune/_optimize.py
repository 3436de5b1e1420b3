"""A generic gradient-descent loop for tuning: optax Adam with gradient clipping, a
progress line, the cost history and its plot. It knows no valve: it takes a jitted
``value_and_grad`` of a cost over a pytree of unconstrained floats."""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._progress import Progress


class OptimizeResult(NamedTuple):
    """What :func:`optimize` returns: the best point seen (unconstrained pytree) and its
    cost, the last point, the cost and gradient norm per iteration (index 0 the start),
    the wall time after each (s, compilation included in the first) and the compile time."""

    best: object
    best_cost: float
    last: object
    history: np.ndarray  # cost at each evaluated point
    grad_norm: np.ndarray
    wall_s: np.ndarray
    compile_s: float


def adam_clipped(learning_rate: float, clip: float):
    """The optimiser: gradient clipped to a global norm ``clip``, then Adam at
    ``learning_rate`` (both in the unconstrained space)."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))


def optimize(value_and_grad, x0, *, iters: int, learning_rate: float = 0.05,
             clip: float = 1.0, desc: str = "tune", progress: bool | None = None,
             callback=None) -> OptimizeResult:
    """Minimise a cost by ``iters`` clipped-Adam steps from ``x0``.

    **Arguments:** `value_and_grad` a function ``x -> (cost, grad)`` (jitted by the caller;
    ``x`` a pytree of floats); `x0` the start; `iters` the number of gradient steps;
    `learning_rate`, `clip` of :func:`adam_clipped`; `desc` the progress line's label;
    `progress` ``True``/``False``/``None`` (:class:`epvajax.Progress`'s rule); `callback`
    called as ``callback(i, x, cost)`` after each evaluation.

    **Returns:** an :class:`OptimizeResult`. A non-finite cost or gradient stops the loop
    (the best point so far is returned).
    """
    opt = adam_clipped(learning_rate, clip)
    x = jax.tree_util.tree_map(jnp.asarray, x0)
    state = opt.init(x)
    hist, gn, wall = [], [], []
    best, best_cost = x, math.inf
    t0 = time.perf_counter()
    with Progress.status(f"{desc}: compiling", enabled=progress):
        c, g = value_and_grad(x)
        c = float(c)
    compile_s = time.perf_counter() - t0
    with Progress(desc, "{desc}: {n}/{total} [{elapsed}]{postfix}", total=iters,
                  enabled=progress) as bar:
        for i in range(iters + 1):
            if i > 0:
                c, g = value_and_grad(x)
                c = float(c)
            norm = float(optax.tree.norm(g))
            hist.append(c)
            gn.append(norm)
            wall.append(time.perf_counter() - t0)
            if callback is not None:
                callback(i, x, c)
            if c < best_cost:
                best, best_cost = x, c
            if not (math.isfinite(c) and math.isfinite(norm)) or i == iters:
                break
            upd, state = opt.update(g, state, x)
            x = optax.apply_updates(x, upd)
            bar.update(i + 1, f"cost {c:.4g} (best {best_cost:.4g})")
    return OptimizeResult(best=best, best_cost=best_cost, last=x, history=np.asarray(hist),
                          grad_norm=np.asarray(gn), wall_s=np.asarray(wall),
                          compile_s=compile_s)


def plot_cost_history(histories, *, ax=None, against="iteration", title=None):
    """Cost against iteration (or wall time) of one or more tuning runs.

    **Arguments:** `histories` a dict ``label -> (x, cost)`` of arrays (x the iteration or
    the wall time, s) or ``label -> cost`` (x the index); `ax` an axes to draw into;
    `against` ``"iteration"`` or ``"wall time (s)"`` (the x label); `title`.

    **Returns:** the matplotlib Figure.
    """
    from matplotlib.figure import Figure

    if ax is None:
        fig = Figure(figsize=(6, 4))
        ax = fig.subplots()
    else:
        fig = ax.figure
    for label, h in histories.items():
        if isinstance(h, tuple):
            x, y = h
        else:
            y = np.asarray(h)
            x = np.arange(y.size)
        ax.plot(np.asarray(x), np.asarray(y), marker=".", label=label)
    ax.set_xlabel(against)
    ax.set_ylabel("cost")
    ax.set_yscale("log")
    if title:
        ax.set_title(title)
    ax.legend()
    ax.grid(True, alpha=0.3)
    return fig

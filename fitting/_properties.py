"""Parameter properties in the dynamax style: per leaf, trainable or frozen, and a bijector.

The properties tree has the structure of :class:`epvajax.Params`, with a
:class:`ParameterProperties` at each leaf. Fitting runs in the unconstrained space of the
trainable leaves only (a flat vector ``u``, one entry per trainable leaf, so the forward-mode
Jacobian has one column per fitted parameter); frozen leaves are held with
``jax.lax.stop_gradient``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from epvajax import PARAM_INFO, PARAM_NAMES, EpvaError, Params, param_range, replace_params

from ._bijectors import Bijector, Interval, Log

#: The parameters ``epvajax fit`` frees when ``--free`` is not given.
DEFAULT_FREE = ("c_f", "cd_in", "cd_out", "alpha_p")


class ParameterProperties(eqx.Module):
    """Whether a leaf is fitted, and the bijector to its unconstrained space."""

    trainable: bool = eqx.field(static=True, default=False)
    bijector: Bijector = eqx.field(static=True, default_factory=Log)


def default_bijector(name: str, params: Params | None = None) -> Bijector:
    """The bijector a fitted parameter gets without user bounds: inside its valid range
    (:func:`epvajax.param_range`, with the relations ``params`` gives).

    Discharge coefficients in (0.05, 1) (their range is (0, 1]; below 0.05 no port of the
    actuator is a port); heat-loss factors in (1/gas_k, 1) (isothermal to adiabatic,
    Eq. 2.20; gas_k of ``params``, else 1.4); any other range with two finite ends in that
    open interval; all else ``low + exp(u)`` above the range's lower end (> 0).
    """
    rng = param_range(name, params)
    if name.startswith("cd_"):
        return Interval(0.05, 1.0)
    if name.startswith("alpha_"):
        k = 1.4 if params is None else float(params.gas_k)
        return Interval(1.0 / k, 1.0)
    if math.isfinite(rng.high):
        return Interval(rng.low, rng.high)
    return Log(rng.low) if rng.low != 0.0 else Log()


def _bound_pair(name: str, pair) -> tuple[float, float]:
    """A ``(low, high)`` fit bound as two floats, low < high, no NaN; one-line errors."""
    if not isinstance(pair, (tuple, list)) or len(pair) != 2 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in pair):
        raise EpvaError(f"fit bounds of {name}: expected (low, high), two numbers, got {pair!r}")
    lo, hi = float(pair[0]), float(pair[1])
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise EpvaError(f"fit bounds of {name}: low {lo:g} must be below high {hi:g}")
    if not math.isfinite(lo):
        raise EpvaError(f"fit bounds of {name}: low {lo:g} must be finite")
    return lo, hi


def bounds_bijectors(bounds: dict | None, free, params: Params) -> dict[str, Bijector]:
    """The bijectors of user fit bounds ``{name: (low, high)}`` (SI): ``Interval(low, high)``,
    or ``Log(low)`` where ``high`` is ``inf``.

    Each bound must name a free parameter, lie inside that parameter's valid range
    (:func:`epvajax.param_range` with the relations of ``params``) and contain its start
    value in ``params`` strictly (the interval is open). Raises :class:`epvajax.EpvaError`,
    one line naming the parameter."""
    out = {}
    for name, pair in (bounds or {}).items():
        if name not in PARAM_NAMES:
            raise EpvaError(f"fit bounds: unknown parameter {name!r}")
        if name not in free:
            raise EpvaError(f"fit bounds: {name!r} is not a free parameter "
                            f"(free: {', '.join(free)})")
        lo, hi = _bound_pair(name, pair)
        rng = param_range(name, params)
        unit = PARAM_INFO[name].unit
        unit = "" if unit == "-" else f" {unit}"
        if lo < rng.low or hi > rng.high:
            raise EpvaError(f"fit bounds of {name}: ({lo:g}, {hi:g}){unit} is not inside its "
                            f"range {rng.describe()}")
        b = Interval(lo, hi) if math.isfinite(hi) else Log(lo)
        x0 = float(getattr(params, name))
        if not lo < x0 < hi:
            raise EpvaError(f"fit bounds of {name}: start value {x0:g}{unit} is outside "
                            f"{b.describe()}")
        out[name] = b
    return out


def default_properties(free=DEFAULT_FREE, bijectors: dict | None = None,
                       params: Params | None = None) -> Params:
    """A properties tree: the named leaves trainable, every other leaf frozen.

    ``bijectors`` maps names to bijectors that replace :func:`default_bijector` (e.g. from
    :func:`bounds_bijectors`); ``params``, the start values, sets the ranges that depend
    on other parameters (``alpha_*`` on ``gas_k``)."""
    free = tuple(free)
    for n in free:
        if n not in PARAM_NAMES:
            raise EpvaError(f"unknown parameter {n!r} in the free set; valid names: "
                            f"{', '.join(sorted(PARAM_NAMES))}")
    if len(set(free)) != len(free):
        raise EpvaError(f"a parameter is named twice in the free set: {', '.join(free)}")
    bij = dict(bijectors or {})
    return Params(**{
        n: ParameterProperties(trainable=n in free,
                               bijector=bij[n] if n in bij else default_bijector(n, params))
        for n in PARAM_NAMES
    })


def trainable_names(props: Params) -> tuple[str, ...]:
    return tuple(n for n in PARAM_NAMES if getattr(props, n).trainable)


def to_unconstrained(params: Params, props: Params) -> jnp.ndarray:
    """The flat unconstrained vector of the trainable leaves (in ``PARAM_NAMES`` order)."""
    names = trainable_names(props)
    u = [getattr(props, n).bijector.inverse(getattr(params, n)) for n in names]
    u = jnp.stack(u) if u else jnp.zeros((0,))
    bad = [n for n, v in zip(names, jax.device_get(u)) if not jnp.isfinite(v)]
    if bad:
        n = bad[0]
        raise EpvaError(f"start value {float(getattr(params, n)):g} of {n!r} is outside its "
                        f"range {getattr(props, n).bijector.describe()}")
    return u


def from_unconstrained(u, params: Params, props: Params) -> Params:
    """``params`` with the trainable leaves replaced by ``forward(u)``; others frozen."""
    names = trainable_names(props)
    frozen = jax.tree.map(jax.lax.stop_gradient, params)
    values = {n: getattr(props, n).bijector.forward(u[i]) for i, n in enumerate(names)}
    return replace_params(frozen, **values) if values else frozen

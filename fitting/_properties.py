"""Parameter properties in the dynamax style: per leaf, trainable or frozen, and a bijector.

The properties tree has the structure of :class:`epvajax.Params`, with a
:class:`ParameterProperties` at each leaf. Fitting runs in the unconstrained space of the
trainable leaves only (a flat vector ``u``, one entry per trainable leaf, so the forward-mode
Jacobian has one column per fitted parameter); frozen leaves are held with
``jax.lax.stop_gradient``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from epvajax import PARAM_NAMES, EpvaError, Params, replace_params

from ._bijectors import Bijector, Interval, Log

#: The parameters ``epvajax fit`` frees when ``--free`` is not given.
DEFAULT_FREE = ("c_f", "cd_in", "cd_out", "alpha_p")


class ParameterProperties(eqx.Module):
    """Whether a leaf is fitted, and the bijector to its unconstrained space."""

    trainable: bool = eqx.field(static=True, default=False)
    bijector: Bijector = eqx.field(static=True, default_factory=Log)


def default_bijector(name: str) -> Bijector:
    """Discharge coefficients in (0.05, 1); heat-loss factors in (0.5, 1) (1 = adiabatic,
    1/k = 0.714 isothermal, Eq. 2.20, with room below for model error); all else > 0."""
    if name.startswith("cd_"):
        return Interval(0.05, 1.0)
    if name.startswith("alpha_"):
        return Interval(0.5, 1.0)
    return Log()


def default_properties(free=DEFAULT_FREE, bijectors: dict | None = None) -> Params:
    """A properties tree: the named leaves trainable, every other leaf frozen."""
    free = tuple(free)
    for n in free:
        if n not in PARAM_NAMES:
            raise EpvaError(f"unknown parameter {n!r} in the free set; valid names: "
                            f"{', '.join(sorted(PARAM_NAMES))}")
    if len(set(free)) != len(free):
        raise EpvaError(f"a parameter is named twice in the free set: {', '.join(free)}")
    bij = dict(bijectors or {})
    return Params(**{
        n: ParameterProperties(trainable=n in free, bijector=bij.get(n, default_bijector(n)))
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

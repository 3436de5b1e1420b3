# ruff: noqa: E402, E501  (diagnostic script: x64 is enabled before the imports)
"""Residual at the exact truth (noise-free synth data), fit model as built by fit()."""

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
import epvajax
import fitting
from epvajax import OperatingPoint
from epvajax._synth import synthesize
from epvajax._units import MM, MS, PSI
from fitting._fit import _Model
from fitting._problem import CYCLE_NUISANCE_BIJECTOR, build_groups, select_cycles
from fitting._properties import default_properties, to_unconstrained

OP = OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0)
B = epvajax.default_params("bench")
TRUE = epvajax.replace_params(
    B,
    **{
        k: float(getattr(B, k)) * f
        for k, f in {"c_f": 1.10, "cd_in": 0.95, "cd_out": 1.05, "alpha_p": 0.97}.items()
    },
)
NC = 6
rec, _ = synthesize(TRUE, OP, NC, offset=0.040 * MM, ripple=0.3 * PSI, jitter=0.05 * MS, seed=11)
rng = np.random.default_rng(11)
rip = rng.standard_normal(NC)
j1 = 0.05 * MS * rng.standard_normal(NC)
j2 = 0.05 * MS * rng.standard_normal(NC)
props = default_properties(fitting.DEFAULT_FREE)
for warmup, lead in (("recording", 1), ("recording", 3), ("cycle", 1)):
    groups = build_groups([select_cycles(rec, None, "x")], lead)
    m = _Model(
        base=TRUE,
        props=props,
        groups=groups,
        n_rec=1,
        n_phys=4,
        nuis_index=(("offset", 0),),
        cycle_kinds=("shift", "lag"),
        n_cycles=NC,
        warmup=warmup,
        loss="l2",
        robust_scale_mm=0.05,
    )
    u = jnp.concatenate(
        [
            to_unconstrained(TRUE, props),
            jnp.asarray([0.040]),
            CYCLE_NUISANCE_BIJECTOR["shift"].inverse(jnp.asarray(j1)),
            CYCLE_NUISANCE_BIJECTOR["lag"].inverse(jnp.asarray(j2 - j1)),
        ]
    )
    r = np.asarray(m.residuals(u)).reshape(NC, -1)
    print(
        f"{warmup} lead {lead}: warm periods {np.asarray(groups[0].warm_periods)}; rms um",
        np.round(np.sqrt(np.mean(r**2, 1)) * 1e3, 3),
        "max",
        np.round(np.max(np.abs(r), 1) * 1e3, 2),
    )

"""Residual at the exact truth (noise-free synth data), fit model as built by fit()."""

import jax.numpy as jnp
import numpy as np

from epvajax import fitting
from epvajax.fitting import (
    CYCLE_NUISANCE_BIJECTOR,
    FitModel,
    build_groups,
    default_properties,
    select_cycles,
    to_unconstrained,
)

from ._truth import TRUE, report, synthetic

NC = 6
rec, rip, j1, j2 = synthetic(NC)
props = default_properties(fitting.DEFAULT_FREE)
for warmup, lead in (("recording", 1), ("recording", 3), ("cycle", 1)):
    groups = build_groups([select_cycles(rec, None, "x")], lead)
    m = FitModel(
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
    report(f"{warmup} lead {lead}: warm periods {np.asarray(groups[0].warm_periods)}", r)

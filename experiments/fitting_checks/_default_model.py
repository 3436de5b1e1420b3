"""The default fit's model (both shipped recordings, 5 cycles each, default settings) and
its start point, as ``fitting.fit`` builds them, for the compile-time diagnostics."""

import os

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)
import fitting  # noqa: E402
import fitting._fit as F  # noqa: E402
from epvajax import default_params  # noqa: E402
from epvajax.bench._csv import read_bench_csv  # noqa: E402
from epvajax.cli._fit import DEFAULT_DATA, data_dir  # noqa: E402
from epvajax.fitting._problem import build_groups, select_cycles  # noqa: E402
from epvajax.fitting._properties import default_properties, to_unconstrained  # noqa: E402


def default_model(files=DEFAULT_DATA, cycles=5, **kw):
    """``(model, u0)`` of the default fit (``files``: data file names; ``kw``: _Model fields)."""
    recs = [read_bench_csv(os.path.join(data_dir(), f))[0] for f in files]
    s = fitting.FitSettings()
    params = default_params("bench")
    sels = [select_cycles(r, cycles, f"r{k}") for k, r in enumerate(recs)]
    groups = build_groups(sels)
    props = default_properties(s.free)
    n_rec = len(recs)
    n_cyc = sum(int(g.meas.shape[0]) for g in groups)
    fields = dict(
        base=params, props=props, groups=groups, n_rec=n_rec, n_phys=4,
        nuis_index=tuple(("offset", r) for r in range(n_rec)), cycle_kinds=("shift", "lag"),
        n_cycles=n_cyc, warmup="recording", loss="l2", robust_scale_mm=0.05,
    )
    m = F._Model(**{**fields, **kw})
    u = jnp.concatenate([to_unconstrained(params, props), jnp.zeros(n_rec + 2 * n_cyc)])
    return m, u

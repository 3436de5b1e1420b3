# ruff: noqa: E501  (diagnostic script)
"""XLA compile CPU time and run time of the fit's programs under XLA compiler options:
``python -m experiments.fitting_checks.compile_options [full|eval|cols] [variant ...]`` (``full``: the LM driver's one
program; ``eval``: residuals; ``cols``: the forward-mode columns alone), the variants of
VARIANTS, each compiled from the same lowering (``default``: XLA's default, which the fit
uses; ``no_fusion_emitters`` halves the compile but changes the results, docs/FITTING.md)."""

import sys
import time

import equinox as eqx
import jax
import numpy as np

from ._default_model import default_model

VARIANTS = {
    "default": {},
    "opt0": {"xla_backend_optimization_level": 0},
    "opt1": {"xla_backend_optimization_level": 1},
    "opt2": {"xla_backend_optimization_level": 2},
    "no_expensive": {"xla_llvm_disable_expensive_passes": True},
    "opt1+no_expensive": {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True},
    "no_fusion_emitters": {"xla_cpu_use_fusion_emitters": False},
    "no_fusion_emitters+opt1": {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1},
}

m, u = default_model()
prog = sys.argv[1] if len(sys.argv) > 1 else "full"
names = sys.argv[2:] or list(VARIANTS)
fn = eqx.filter_jit({"full": lambda m, u: m.evaluate_jacobian(u),
                     "eval": lambda m, u: m.evaluate(u),
                     "cols": lambda m, u: m.ad_columns(u)}[prog])
c0 = time.process_time()
low = fn.lower(m, u)
print(f"{prog}: trace+lower {time.process_time() - c0:.1f} cpu-s; HLO {len(low.as_text())} chars", flush=True)
ref = None
for name in names:
    opts = VARIANTS[name]
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        comp = low.compile(compiler_options=opts) if opts else low.compile()
    except Exception as exc:  # noqa: BLE001
        print(f"{name}: rejected ({type(exc).__name__}: {str(exc)[:200]})", flush=True)
        continue
    c1, w1 = time.process_time(), time.perf_counter()
    args = (m, u)
    # the compiled object takes the dynamic leaves as eqx.filter_jit's lowering flattened them
    out = comp(*args)
    jax.block_until_ready(out)
    runs = []
    for _ in range(3):
        c2, w2 = time.process_time(), time.perf_counter()
        out = comp(*args)
        jax.block_until_ready(out)
        runs.append((time.process_time() - c2, time.perf_counter() - w2))
    leaves = [np.asarray(x) for x in jax.tree.leaves(out)]
    if ref is None:
        ref = leaves
    dev = max(float(np.max(np.abs(a - b))) for a, b in zip(leaves, ref))
    run_c = min(r[0] for r in runs)
    run_w = min(r[1] for r in runs)
    print(f"{name}: XLA compile {c1 - c0:.1f} cpu-s ({w1 - w0:.1f} wall); run {run_c:.2f} cpu-s ({run_w:.2f} wall, best of 3); max |diff| vs first {dev:.3g}", flush=True)

"""Shared set-up of the residual-at-truth diagnostics: noise-free synthetic 24 ms bench cycles
with offset, supply ripple and solenoid jitter, from parameters 3-10 % off the bench preset."""

import numpy as np

import epvajax  # enables float64
from epvajax import OperatingPoint
from epvajax.bench import synthesize
from epvajax.units import MM, MS, PSI

OP = OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0)  # the 5000 rpm bench point
B = epvajax.default_params("bench")
FACTORS = {"c_f": 1.10, "cd_in": 0.95, "cd_out": 1.05, "alpha_p": 0.97}
TRUE = epvajax.replace_params(B, **{k: float(getattr(B, k)) * f for k, f in FACTORS.items()})
OFFSET = 0.040 * MM
SEED = 11


def synthetic(nc):
    """``nc`` chained noise-free cycles and the draws that made them, as ``synthesize`` draws
    them: (recording, unit ripple draws, solenoid-1 jitter s, solenoid-2 jitter s)."""
    rec, _ = synthesize(TRUE, OP, nc, offset=OFFSET, ripple=0.3 * PSI, jitter=0.05 * MS, seed=SEED)
    rng = np.random.default_rng(SEED)
    rip = rng.standard_normal(nc)
    j1 = 0.05 * MS * rng.standard_normal(nc)
    j2 = 0.05 * MS * rng.standard_normal(nc)
    return rec, rip, j1, j2


def report(label, r_mm):
    """Print the per-cycle rms and max of residuals ``r_mm`` (cycles, samples) in um."""
    r = np.asarray(r_mm)
    print(f"{label}: rms um", np.round(np.sqrt(np.mean(r**2, 1)) * 1e3, 3),
          "max", np.round(np.max(np.abs(r), 1) * 1e3, 2))  # fmt: skip

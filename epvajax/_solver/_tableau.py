"""The Tsit5 method's coefficients: Butcher tableau, error weights and dense output.

The tableau is diffrax's own (``diffrax.Tsit5.tableau``), so the batched solver and the
stored-step adjoint take the same steps as ``diffrax.Tsit5``; the dense-output polynomial
is Tsitouras (2011), as in diffrax.
"""

from __future__ import annotations

import diffrax
import jax.numpy as jnp
import numpy as np

_TABLEAU = diffrax.Tsit5.tableau

#: Weights of the new state and of the error estimate over the 7 stages.
B_SOL = np.asarray(_TABLEAU.b_sol, dtype=np.float64)
B_ERR = np.asarray(_TABLEAU.b_error, dtype=np.float64)
#: Row i holds the weights of stages 1..i for stage i + 1 (zero-padded to 7 x 7).
A_PAD = np.zeros((7, 7))
for _i, _row in enumerate(_TABLEAU.a_lower):
    A_PAD[_i + 1, : len(_row)] = np.asarray(_row, dtype=np.float64)

#: PI step-size rule (diffrax.PIDController with pcoeff 0.4, icoeff 0.3, error order 5).
SAFETY, FACTOR_MIN, FACTOR_MAX = 0.9, 0.2, 10.0
ERROR_ORDER = 5.0

#: diffrax result codes reported per lane (so ``check_trace`` can name them).
RESULT_OK = 0
RESULT_MAX_STEPS = 1


def dense_weights(theta):
    """Tsit5's dense-output weights b_i(theta), i = 1..7 (Tsitouras 2011, as in diffrax).

    ``theta`` in [0, 1] is the fraction of the step; returns shape (7,) + theta.shape.
    """
    t = theta
    b1 = (
        -1.0530884977290216
        * t
        * (t - 1.3299890189751412)
        * (t**2 - 1.4364028541716351 * t + 0.7139816917074209)
    )
    b2 = 0.1017 * t**2 * (t**2 - 2.1966568338249754 * t + 1.2949852507374631)
    b3 = 2.490627285651252793 * t**2 * (t**2 - 2.38535645472061657 * t + 1.57803468208092486)
    b4 = -16.54810288924490272 * (t - 1.21712927295533244) * (t - 0.61620406037800089) * t**2
    b5 = 47.37952196281928122 * (t - 1.203071208372362603) * (t - 0.658047292653547382) * t**2
    b6 = -34.87065786149660974 * (t - 1.2) * (t - 0.666666666666666667) * t**2
    b7 = 2.5 * (t - 1) * (t - 0.6) * t**2
    return jnp.stack([b1, b2, b3, b4, b5, b6, b7])

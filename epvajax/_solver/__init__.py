"""The solver layer: integrators that know no model.

Each takes the vector field (and, where the model switches, what varies per segment) as
arguments: the batched segment-aware Tsit5 (:func:`solve_segments`), one diffrax solve
(:func:`diffrax_solve`), the stored-step discrete adjoint (:func:`stored_step_solve`) and
the step-size controller that keeps a differentiated solve's steps inside Tsit5's
stability limit (:class:`StabilityCap`).
The Tsit5 coefficients are diffrax's own (``_tableau``). The package is private: the model
layers use it through these names.
"""

from ._adjoint import stored_step_solve as stored_step_solve
from ._diffrax import diffrax_solve as diffrax_solve
from ._rk import MAX_COMPONENT_TANGENTS as MAX_COMPONENT_TANGENTS
from ._rk import solve_segments as solve_segments
from ._stiffness import STABILITY_LIMIT as STABILITY_LIMIT
from ._stiffness import StabilityCap as StabilityCap
from ._tableau import RESULT_MAX_STEPS as RESULT_MAX_STEPS
from ._tableau import RESULT_OK as RESULT_OK

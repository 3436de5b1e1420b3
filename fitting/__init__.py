"""Gradient-based identification of the level-one parameters from bench recordings.

Parameters in the dynamax style (a properties tree of trainable/frozen flags and bijectors
to unconstrained space), Levenberg-Marquardt on forward-mode sensitivities by default
(optimistix and optax optimisers selectable), joint fits over many recordings with every
cycle its own experiment (vmapped), nuisance parameters per recording, and the uncertainty
of the result from the Gauss-Newton matrix. See docs/FITTING.md.
"""

from ._bijectors import Affine as Affine
from ._bijectors import Bijector as Bijector
from ._bijectors import Interval as Interval
from ._bijectors import Log as Log
from ._fit import METHODS as METHODS
from ._fit import FitSettings as FitSettings
from ._fit import fit as fit
from ._properties import DEFAULT_FREE as DEFAULT_FREE
from ._properties import ParameterProperties as ParameterProperties
from ._properties import default_properties as default_properties
from ._properties import from_unconstrained as from_unconstrained
from ._properties import to_unconstrained as to_unconstrained
from ._report import report_figure as report_figure
from ._result import FitResult as FitResult
from ._result import ParamEstimate as ParamEstimate

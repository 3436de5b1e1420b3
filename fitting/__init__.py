"""Gradient-based identification of the level-one parameters from bench recordings.

Parameters in the dynamax style (a properties tree of trainable/frozen flags and bijectors
to unconstrained space), Levenberg-Marquardt on forward-mode sensitivities by default
(optimistix and optax optimisers selectable), joint fits over many recordings with every
cycle its own experiment (vmapped), nuisance parameters per recording and per cycle, and
the uncertainty of the result from the Gauss-Newton matrix. See docs/FITTING.md.

Layers: :func:`build_problem` (recordings -> :class:`FitProblem`: the :class:`FitModel` of
the residuals and its start point), :func:`drive_problem` (the optimiser; :func:`lm_drive`
with the stopping rules of :func:`accepted_step_verdict` and :func:`stall_verdict`), and
the statistics at the optimum (:class:`FitResult`); :func:`fit` runs the three. The model
behind the residuals is ``FitModel.lift_fn`` (the level-one solve, :func:`group_lift_raw`,
by default), so any lift model can be fitted the same way.
"""

from ._bijectors import Affine as Affine
from ._bijectors import Bijector as Bijector
from ._bijectors import Interval as Interval
from ._bijectors import Log as Log
from ._driver import DriveResult as DriveResult
from ._driver import lm_drive as lm_drive
from ._fit import METHODS as METHODS
from ._fit import FitProblem as FitProblem
from ._fit import FitSettings as FitSettings
from ._fit import build_problem as build_problem
from ._fit import drive_problem as drive_problem
from ._fit import fit as fit
from ._model import FitModel as FitModel
from ._model import evaluate_full as evaluate_full
from ._problem import CYCLE_NUISANCE_BIJECTOR as CYCLE_NUISANCE_BIJECTOR
from ._problem import WARMUP_PERIODS as WARMUP_PERIODS
from ._problem import Group as Group
from ._problem import Selection as Selection
from ._problem import build_groups as build_groups
from ._problem import group_lift_raw as group_lift_raw
from ._problem import select_cycles as select_cycles
from ._profile import CHI2_95 as CHI2_95
from ._profile import ProfileInterval as ProfileInterval
from ._profile import profile_intervals as profile_intervals
from ._profile import profile_problem as profile_problem
from ._properties import DEFAULT_FREE as DEFAULT_FREE
from ._properties import ParameterProperties as ParameterProperties
from ._properties import bounds_bijectors as bounds_bijectors
from ._properties import default_properties as default_properties
from ._properties import from_unconstrained as from_unconstrained
from ._properties import to_unconstrained as to_unconstrained
from ._report import report_figure as report_figure
from ._result import FitResult as FitResult
from ._result import ParamEstimate as ParamEstimate
from ._stopping import MAX_REJECTIONS as MAX_REJECTIONS
from ._stopping import accepted_step_verdict as accepted_step_verdict
from ._stopping import below_resolution as below_resolution
from ._stopping import gauss_newton_distance as gauss_newton_distance
from ._stopping import gauss_newton_step as gauss_newton_step
from ._stopping import is_small_loss_change as is_small_loss_change
from ._stopping import is_small_step as is_small_step
from ._stopping import no_progress as no_progress
from ._stopping import promised_gain as promised_gain
from ._stopping import stall_conditions as stall_conditions
from ._stopping import stall_verdict as stall_verdict
from ._summary import Z95 as Z95
from ._residuals import CONSISTENCY_LEVEL as CONSISTENCY_LEVEL
from ._residuals import TIMING_FRACTION as TIMING_FRACTION
from ._residuals import CycleTrace as CycleTrace
from ._validate import ValidationReport as ValidationReport
from ._residuals import ValidationStats as ValidationStats
from ._residuals import consistency_test as consistency_test
from ._residuals import crossing_times as crossing_times
from ._residuals import effective_samples as effective_samples
from ._residuals import residual_autocorrelation as residual_autocorrelation
from ._validate import validate as validate
from ._residuals import validation_statistics as validation_statistics
from ._validate_plot import validation_figure as validation_figure

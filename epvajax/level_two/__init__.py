"""The level-two model of the EPVA (thesis chapter 3): piecewise second-order stages.

Closed-form stage solutions (:func:`level_two_cycle`, :func:`cycle_trace`), a diffrax
integration of the same equations (:func:`integrate_level_two`) and the model reduction
from level-one traces (:func:`reduce_level_one`).
"""

from ._model import DEFAULT_DT_OFF as DEFAULT_DT_OFF
from ._model import LevelTwoCycle as LevelTwoCycle
from ._model import LevelTwoParams as LevelTwoParams
from ._model import air_fraction_for_lift as air_fraction_for_lift
from ._model import closing_stage as closing_stage
from ._model import cycle_trace as cycle_trace
from ._model import damper_area as damper_area
from ._model import damper_excess_force as damper_excess_force
from ._model import level_two_cycle as level_two_cycle
from ._model import level_two_params as level_two_params
from ._model import lock_equilibrium as lock_equilibrium
from ._model import lock_force as lock_force
from ._model import peak_after_pulse as peak_after_pulse
from ._model import simulate_level_two as simulate_level_two
from ._reduce import FIT_NAMES as FIT_NAMES
from ._reduce import Reduction as Reduction
from ._reduce import reduce_level_one as reduce_level_one
from ._stage import dominant_rate as dominant_rate
from ._stage import stage_state as stage_state
from ._stage import time_to_peak as time_to_peak

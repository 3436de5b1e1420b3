"""Adaptive lift and timing control of the intake valve (thesis Secs. 3.3-3.5, 5.3).

Layers inside the package, lowest first: the coil current, detection, feedforward and MIT
window (``_current``, ``_detect``, ``_feedforward``, ``_mit``); the plants (``_plant``); the
loop (``_loop``); offline identification (``_identify``), the bench variation model
(``_variation``) and the level-two reduction of the level-one plant (``_reduction``); the
whole run (``_run``) and its figure (``_plots``).
"""

from ._current import CurrentShape as CurrentShape
from ._current import solenoid_current as solenoid_current
from ._detect import CyclePoints as CyclePoints
from ._detect import detect_points as detect_points
from ._detect import solenoid_delay as solenoid_delay
from ._feedforward import delta1_exact as delta1_exact
from ._feedforward import delta1_first_order as delta1_first_order
from ._feedforward import delta1_hat as delta1_hat
from ._feedforward import delta2_first_order as delta2_first_order
from ._feedforward import free_return_exact as free_return_exact
from ._feedforward import return_time_exact as return_time_exact
from ._identify import CycleData as CycleData
from ._identify import cycles_from_recording as cycles_from_recording
from ._identify import identify_gradient as identify_gradient
from ._identify import identify_mit as identify_mit
from ._loop import ControllerState as ControllerState
from ._loop import IntakeSettings as IntakeSettings
from ._loop import Reference as Reference
from ._loop import Schedule as Schedule
from ._loop import controller_update as controller_update
from ._loop import initial_controller as initial_controller
from ._loop import run_loop as run_loop
from ._mit import WindowResult as WindowResult
from ._mit import mit_window as mit_window
from ._plant import Command as Command
from ._plant import HeadPlant as HeadPlant
from ._plant import LevelOnePlant as LevelOnePlant
from ._plant import LevelTwoPlant as LevelTwoPlant
from ._plant import Measurement as Measurement
from ._plant import Variation as Variation
from ._plots import plot_run as plot_run
from ._reduction import level_one_model as level_one_model
from ._reduction import level_one_settings as level_one_settings
from ._reduction import reduction_start as reduction_start
from ._run import bench_air_fraction as bench_air_fraction
from ._run import intake_run as intake_run
from ._run import summarize as summarize
from ._variation import calibrate_variation as calibrate_variation

"""Exhaust valve (thesis chapter 4, Sec. 5.4): in-cylinder pressure, predictive lift control.

- :func:`peak_displacement` (Eq. 4.12) and :func:`predict_state` (Eq. 4.28): branch-free
  closed forms of the linear valve model in all four cases, the PDC and ICP of one segment;
- :func:`predict_peak` (PDC, Sec. 4.3.1) and :func:`predict_pulse_end` (ICP, Sec. 4.3.2):
  the loop's predictions on the piecewise segment model (across the F_b breaks), with
  :func:`kalman_step` (4.29)-(4.30) the steps of one sample of the real-time loop;
- back pressure: in-cylinder blowdown (4.3)-(4.9) or the bench's chamber (Sec. 5.2.1);
- the exhaust plant: the level-two actuator with F_b = P A_valve (4.1)-(4.2), or the
  level-one one (:func:`level_one_open_loop` for one open-loop cycle);
- the loop under ``lax.scan`` (:func:`run`), the controller's model (:func:`fit_model`,
  :func:`identify_level_one`), the lag table of Sec. 4.5. See ``docs/EXHAUST.md``.
"""

from ._api import control_exhaust as control_exhaust
from ._api import exhaust_lags as exhaust_lags
from ._api import summarize as summarize
from ._config import ExhaustConfig as ExhaustConfig
from ._config import chamber_settings as chamber_settings
from ._config import with_settings as with_settings
from ._cylinder import chamber_gas as chamber_gas
from ._cylinder import draw_chamber_drop as draw_chamber_drop
from ._cylinder import draw_p_evo as draw_p_evo
from ._identify import fit_model as fit_model
from ._identify import identify_level_one as identify_level_one
from ._kalman import design_observer as design_observer
from ._kalman import solve_filter_are as solve_filter_are
from ._lags import LAG_SWEEP_MS as LAG_SWEEP_MS
from ._lags import TABLE_LIFTS as TABLE_LIFTS
from ._lags import lag_table as lag_table
from ._lags import realtime_table as realtime_table
from ._lags import with_closing as with_closing
from ._lags import with_table as with_table
from ._linear import peak_displacement as peak_displacement
from ._linear import predict_state as predict_state
from ._loop import CLOSING_FRACTION as CLOSING_FRACTION
from ._loop import CycleOut as CycleOut
from ._loop import closing_time as closing_time
from ._loop import kalman_step as kalman_step
from ._loop import nominal_chamber_mass as nominal_chamber_mass
from ._loop import predict_peak as predict_peak
from ._loop import predict_pulse_end as predict_pulse_end
from ._loop import run as run
from ._loop import run_single_cycles as run_single_cycles
from ._loop import run_with_draws as run_with_draws
from ._loop import s1_off_command as s1_off_command
from ._loop import table_lag as table_lag
from ._make import make_config as make_config
from ._piecewise import SegmentModel as SegmentModel
from ._piecewise import fit_segments as fit_segments
from ._plant_l1 import level_one_open_loop as level_one_open_loop
from ._settings import FF_PIVOT as FF_PIVOT
from ._settings import SETTINGS_INFO as SETTINGS_INFO
from ._settings import ExhaustSettings as ExhaustSettings
from ._settings import default_settings as default_settings
from ._settings import replace_settings as replace_settings

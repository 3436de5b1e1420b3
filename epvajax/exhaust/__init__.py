"""Exhaust valve (thesis chapter 4, Sec. 5.4): in-cylinder pressure, predictive lift control.

- :func:`peak_displacement` (PDC, Sec. 4.3.1) and :func:`predict_state` (ICP, Sec. 4.3.2):
  branch-free closed forms of the linear valve model in all four cases;
- back pressure: in-cylinder blowdown (4.3)-(4.9) or the bench's chamber (Sec. 5.2.1);
- the exhaust plant: the level-two actuator with F_b = P A_valve (4.1)-(4.2);
- the Kalman estimator (4.29)-(4.30), the real-time loop under ``lax.scan``, the lag table
  of Sec. 4.5. See ``docs/EXHAUST.md``.
"""

from ._api import control_exhaust as control_exhaust
from ._api import exhaust_lags as exhaust_lags
from ._api import summarise as summarise
from ._control import CycleOut as CycleOut
from ._control import ExhaustConfig as ExhaustConfig
from ._control import fit_model as fit_model
from ._control import identify_level_one as identify_level_one
from ._control import make_config as make_config
from ._control import run as run
from ._control import run_jit as run_jit
from ._kalman import design_observer as design_observer
from ._kalman import solve_filter_are as solve_filter_are
from ._lags import lag_table as lag_table
from ._linear import peak_displacement as peak_displacement
from ._linear import predict_state as predict_state
from ._piecewise import SegmentModel as SegmentModel
from ._piecewise import fit_segments as fit_segments
from ._piecewise import icp as icp
from ._piecewise import pdc as pdc
from ._settings import SETTINGS_INFO as SETTINGS_INFO
from ._settings import ExhaustSettings as ExhaustSettings
from ._settings import default_settings as default_settings
from ._settings import replace_settings as replace_settings

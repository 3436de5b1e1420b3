"""The level-one model (chapter 2): the full nonlinear physics of the actuator.

Solenoids, spool valves, inlet and outlet port valves, the actuator chamber's mass and
energy balance with choked and unchoked flow (:mod:`._flow`, Eqs. (2.20)-(2.27)), heat
loss, piston and valve, hydraulic latch and damper (:func:`level_one_derivatives`); its
integration (:func:`simulate` and its batched forms), lift metrics, an exported ODE for
other solvers, and plots; the 3-valve head of Sec. 5.2.1 on its shared supply (:mod:`._supply`).
"""

from . import _metrics as metrics
from ._export import ExportedODE as ExportedODE
from ._export import export_ode as export_ode
from ._export import solve_ivp_restarting as solve_ivp_restarting
from ._flow import choked_gamma as choked_gamma
from ._flow import critical_ratio as critical_ratio
from ._flow import flow_function as flow_function
from ._flow import mass_flow as mass_flow
from ._metrics import OPEN_THRESHOLD as OPEN_THRESHOLD
from ._metrics import Metrics as Metrics
from ._metrics import cycle_metrics as cycle_metrics
from ._metrics import per_cycle_metrics as per_cycle_metrics
from ._metrics import trace_metrics as trace_metrics
from ._model import LIFT_INDEX as LIFT_INDEX
from ._model import N_STATES as N_STATES
from ._model import STATE_INDEX as STATE_INDEX
from ._model import STATE_NAMES as STATE_NAMES
from ._model import STATE_SCALE as STATE_SCALE
from ._model import VELOCITY_INDEX as VELOCITY_INDEX
from ._model import commands as commands
from ._model import level_one_derivatives as level_one_derivatives
from ._model import level_one_terms as level_one_terms
from ._model import observe as observe
from ._model import rest_state as rest_state
from ._plots import plot_matrix as plot_matrix
from ._plots import plot_trace as plot_trace
from ._simulate import ATOL as ATOL
from ._simulate import MAX_STEPS as MAX_STEPS
from ._simulate import RTOL as RTOL
from ._simulate import step_budget as step_budget
from ._simulate import Trace as Trace
from ._simulate import broadcast_params as broadcast_params
from ._simulate import check_trace as check_trace
from ._simulate import sample_count as sample_count
from ._simulate import simulate as simulate
from ._simulate import simulate_batch as simulate_batch
from ._simulate import simulate_cycle as simulate_cycle
from ._simulate import simulate_matrix as simulate_matrix
from ._simulate import simulate_with_steps as simulate_with_steps
from ._simulate import solve_batch as solve_batch
from ._simulate import thesis_matrix as thesis_matrix
from ._supply import EXHAUST_LEAD_DEG as EXHAUST_LEAD_DEG
from ._supply import HEAD_INDEX as HEAD_INDEX
from ._supply import N_HEAD as N_HEAD
from ._supply import HeadTiming as HeadTiming
from ._supply import HeadTrace as HeadTrace
from ._supply import Supply as Supply
from ._supply import head_derivatives as head_derivatives
from ._supply import head_rest_state as head_rest_state
from ._supply import head_timing as head_timing
from ._supply import recovery_time as recovery_time
from ._supply import simulate_head as simulate_head
from ._supply import supply_pressures as supply_pressures
from ._supply import supply_rates as supply_rates
from ._supply import supply_rest as supply_rest
from ._table import format_matrix_table as format_matrix_table
from ._table import matrix_table as matrix_table
from ._thesis import CH2_REPORTED as CH2_REPORTED
from ._thesis import CH2_RISE_40PSI_MS as CH2_RISE_40PSI_MS

"""epvajax: a differentiable JAX simulator of electro-pneumatic valve actuators (EPVA).

float64 is enabled on import (``jax_enable_x64``): the pneumatic model is stiff and its
gradients turn to NaN in float32. Importing epvajax therefore changes JAX's global default
dtype to float64 for the whole process; this is deliberate and documented in the README.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import lsq as lsq  # noqa: E402
from . import units as units  # noqa: E402
from ._errors import EpvaError as EpvaError  # noqa: E402
from ._data import shipped_data as shipped_data  # noqa: E402
from ._data import shipped_recordings as shipped_recordings  # noqa: E402
from ._io import atomic_write_bytes as atomic_write_bytes  # noqa: E402
from ._io import atomic_write_text as atomic_write_text  # noqa: E402
from ._io import save_figure as save_figure  # noqa: E402
from ._operating import Drive as Drive  # noqa: E402
from ._operating import OperatingPoint as OperatingPoint  # noqa: E402
from ._operating import stack_drives as stack_drives  # noqa: E402
from ._params import PARAM_INFO as PARAM_INFO  # noqa: E402
from ._params import PARAM_NAMES as PARAM_NAMES  # noqa: E402
from ._params import PARAM_RELATIONS as PARAM_RELATIONS  # noqa: E402
from ._params import PRESETS as PRESETS  # noqa: E402
from ._params import ParamInfo as ParamInfo  # noqa: E402
from ._params import ParamRange as ParamRange  # noqa: E402
from ._params import ParamRelation as ParamRelation  # noqa: E402
from ._params import Params as Params  # noqa: E402
from ._params import check_param_value as check_param_value  # noqa: E402
from ._params import check_params as check_params  # noqa: E402
from ._params import default_params as default_params  # noqa: E402
from ._params import get_param as get_param  # noqa: E402
from ._params import param_range as param_range  # noqa: E402
from ._params import params_from_dict as params_from_dict  # noqa: E402
from ._params import params_to_dict as params_to_dict  # noqa: E402
from ._params import replace_params as replace_params  # noqa: E402
from ._progress import Progress as Progress  # noqa: E402

#: The package version (the one place it is stated; pyproject.toml reads it from here).
__version__ = "0.1.0"

# --- level-one model (chapter 2)
from . import level_one as level_one  # noqa: E402
from .level_one import LIFT_INDEX as LIFT_INDEX  # noqa: E402
from .level_one import N_STATES as N_STATES  # noqa: E402
from .level_one import STATE_NAMES as STATE_NAMES  # noqa: E402
from .level_one import VELOCITY_INDEX as VELOCITY_INDEX  # noqa: E402
from .level_one import ExportedODE as ExportedODE  # noqa: E402
from .level_one import Metrics as Metrics  # noqa: E402
from .level_one import Trace as Trace  # noqa: E402
from .level_one import check_trace as check_trace  # noqa: E402
from .level_one import export_ode as export_ode  # noqa: E402
from .level_one import level_one_derivatives as level_one_derivatives  # noqa: E402
from .level_one import metrics as metrics  # noqa: E402
from .level_one import rest_state as rest_state  # noqa: E402
from .level_one import simulate as simulate  # noqa: E402
from .level_one import simulate_batch as simulate_batch  # noqa: E402
from .level_one import simulate_cycle as simulate_cycle  # noqa: E402
from .level_one import simulate_matrix as simulate_matrix  # noqa: E402
from .level_one import solve_ivp_restarting as solve_ivp_restarting  # noqa: E402
from .level_one import thesis_matrix as thesis_matrix  # noqa: E402

# --- level-two model (chapter 3)
from . import level_two as level_two  # noqa: E402

# --- bench recordings
from . import bench as bench  # noqa: E402
from .bench import Recording as Recording  # noqa: E402
from .bench import read_bench_csv as read_bench_csv  # noqa: E402
from .bench import write_bench_csv as write_bench_csv  # noqa: E402

# --- controllers: intake (chapters 3 and 5) and exhaust (chapter 4)
from . import exhaust as exhaust  # noqa: E402
from . import intake as intake  # noqa: E402

# --- sweeps of operating matrices: grids, chunked vmapped solves, devices, hosts
from . import sweeps as sweeps  # noqa: E402
from ._sharding import shard_map_batch as shard_map_batch  # noqa: E402
from .sweeps import Grid as Grid  # noqa: E402
from .sweeps import SweepModel as SweepModel  # noqa: E402
from .sweeps import SweepResult as SweepResult  # noqa: E402
from .sweeps import grid_from_dict as grid_from_dict  # noqa: E402
from .sweeps import load_grid as load_grid  # noqa: E402
from .sweeps import plot_sweep as plot_sweep  # noqa: E402
from .sweeps import sweep as sweep  # noqa: E402

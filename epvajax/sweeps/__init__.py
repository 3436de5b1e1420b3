"""Operating-matrix sweeps at scale: grid files, sweep models, chunked vmapped solves
(sharded over devices and processes), resumable chunk store, and plots.

Modules: ``_grid`` (grid, TOML file, expansion to points), ``_models`` (what is solved at
each point), ``_run`` (the :func:`sweep` driver), ``_store`` (chunk parts, resume, CSV),
``_result`` (:class:`SweepResult`), ``_plots``. Format of grid files: ``docs/SWEEP.md``.
"""

from ._grid import MAX_POINTS as MAX_POINTS
from ._grid import OP_INPUTS as OP_INPUTS
from ._grid import Grid as Grid
from ._grid import PointTable as PointTable
from ._grid import expand as expand
from ._grid import grid_from_dict as grid_from_dict
from ._grid import load_grid as load_grid
from ._models import LEVEL_ONE_COLUMNS as LEVEL_ONE_COLUMNS
from ._models import SweepModel as SweepModel
from ._models import level_one_batch_fn as level_one_batch_fn
from ._models import level_one_point_fn as level_one_point_fn
from ._plots import plot_sweep as plot_sweep
from ._result import STATUS_FAILED as STATUS_FAILED
from ._result import STATUS_INVALID as STATUS_INVALID
from ._result import STATUS_OK as STATUS_OK
from ._result import SweepResult as SweepResult
from ._result import result_message as result_message
from ._run import MAX_AUTO_CHUNK as MAX_AUTO_CHUNK
from ._run import sweep as sweep

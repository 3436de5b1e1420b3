"""Operating-matrix sweeps at scale: grid files, sweep models, chunked vmapped solves
(sharded over devices), resumable chunk store, and plots."""

from ._sweep import LEVEL_ONE_COLUMNS as LEVEL_ONE_COLUMNS
from ._sweep import Grid as Grid
from ._sweep import PointTable as PointTable
from ._sweep import SweepModel as SweepModel
from ._sweep import SweepResult as SweepResult
from ._sweep import expand as expand
from ._sweep import grid_from_dict as grid_from_dict
from ._sweep import level_one_batch_fn as level_one_batch_fn
from ._sweep import level_one_point_fn as level_one_point_fn
from ._sweep import load_grid as load_grid
from ._sweep import plot_sweep as plot_sweep
from ._sweep import result_message as result_message
from ._sweep import sweep as sweep

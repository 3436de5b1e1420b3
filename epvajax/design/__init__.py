"""Design of the bench experiment: which operating points to record, and how many cycles
at each, so that a fit of the free parameters is as precise as possible.

D-optimal exact designs over the candidate operating points of a sweep grid: the Fisher
information of one recorded cycle at each candidate from the fit's own model and nuisances
(``_information``: one batched forward-mode solve over every candidate), greedy addition
then Fedorov exchange (``_exchange``), the plan with its expected standard errors beside
the chapter-2 operating matrix's, and its CSV (``_plan``). See docs/DESIGN.md.
"""

from ._exchange import EXCHANGE_TOL as EXCHANGE_TOL
from ._exchange import d_efficiency_bound as d_efficiency_bound
from ._exchange import d_optimal_counts as d_optimal_counts
from ._exchange import exchange as exchange
from ._exchange import greedy_counts as greedy_counts
from ._exchange import logdet as logdet
from ._information import DEFAULT_SIGMA as DEFAULT_SIGMA
from ._information import WARM_PERIODS as WARM_PERIODS
from ._information import candidate_information as candidate_information
from ._plan import PLAN_COLUMNS as PLAN_COLUMNS
from ._plan import DesignResult as DesignResult
from ._plan import design_plan as design_plan
from ._plan import grid_candidates as grid_candidates
from ._plan import plan_csv as plan_csv
from ._plan import plan_stderr as plan_stderr
from ._plan import read_plan as read_plan
from ._plan import spread_counts as spread_counts
from ._plan import write_plan as write_plan

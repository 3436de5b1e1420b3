"""Controllers tuned by gradients through the closed loop (thesis Ch. 5, L1687-L1810).

The intake loop's tunable settings (MIT gains, PI gains, the feedforward's step transfer,
the switch thresholds) as a dict of logarithms, a batch-averaged closed-loop cost on the
chapter-5 reference sequence over disturbance draws, clipped Adam through ``jax.grad`` of
the (smoothed) loop, gains files for the CLI, and the exhaust valve's counterpart
(``_exhaust``). Generic pieces (the optimiser loop, the cost plot, gains files, the seed
rule) serve both valves. See docs/TUNING.md.
"""

from ._compare import cma_tune as cma_tune
from ._cost import CH5_REFERENCES_MM as CH5_REFERENCES_MM
from ._cost import CostTerms as CostTerms
from ._cost import IntakeTuneSettings as IntakeTuneSettings
from ._cost import cost_terms as cost_terms
from ._cost import intake_cost as intake_cost
from ._exhaust import EXHAUST_CASES as EXHAUST_CASES
from ._exhaust import EXHAUST_TUNABLE as EXHAUST_TUNABLE
from ._exhaust import ExhaustCostTerms as ExhaustCostTerms
from ._exhaust import ExhaustTuneSettings as ExhaustTuneSettings
from ._exhaust import evaluate_exhaust as evaluate_exhaust
from ._exhaust import exhaust_cost as exhaust_cost
from ._exhaust import exhaust_from_unconstrained as exhaust_from_unconstrained
from ._exhaust import exhaust_settings_with as exhaust_settings_with
from ._exhaust import exhaust_to_unconstrained as exhaust_to_unconstrained
from ._exhaust import exhaust_value_and_grad as exhaust_value_and_grad
from ._exhaust import tune_exhaust as tune_exhaust
from ._gains import apply_gains as apply_gains
from ._gains import read_gains as read_gains
from ._gains import write_gains as write_gains
from ._intake import FLOOR_TUNABLE as FLOOR_TUNABLE
from ._intake import LIFT_TUNABLE as LIFT_TUNABLE
from ._intake import LINEAR_TUNABLE as LINEAR_TUNABLE
from ._intake import TIMING_TUNABLE as TIMING_TUNABLE
from ._intake import ZERO_START as ZERO_START
from ._intake import IntakeProblem as IntakeProblem
from ._intake import from_unconstrained as from_unconstrained
from ._intake import rollout as rollout
from ._intake import to_unconstrained as to_unconstrained
from ._optimize import OptimizeResult as OptimizeResult
from ._optimize import adam_clipped as adam_clipped
from ._optimize import optimize as optimize
from ._optimize import plot_cost_history as plot_cost_history
from ._prior import calibrate_slope_mean as calibrate_slope_mean
from ._result import TuneResult as TuneResult
from ._seeds import EVAL_SEED_MIN as EVAL_SEED_MIN
from ._seeds import evaluation_seeds as evaluation_seeds
from ._seeds import tuning_seeds as tuning_seeds
from ._tune import evaluate_intake as evaluate_intake
from ._tune import intake_problem as intake_problem
from ._tune import make_cost as make_cost
from ._tune import seed_keys as seed_keys
from ._tune import tune_intake as tune_intake

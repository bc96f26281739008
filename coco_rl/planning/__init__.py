"""Goal-image MPC planners (VP²'s CEM and MPPI, categorical CEM, exhaustive search) on
TorchRL's ``MPCPlannerBase``, and the goal-image cost they minimise (``docs/planning.md``).

Examples:
    >>> from coco_rl.planning import CEMGoalPlanner, GoalImageCost, MPPIGoalPlanner
    >>> from torchrl.modules.planners import MPCPlannerBase
    >>> issubclass(CEMGoalPlanner, MPCPlannerBase) and issubclass(MPPIGoalPlanner, MPCPlannerBase)
    True
"""

from .cost import GoalImageCost, as_unit_float
from .planners import (
    CategoricalCEMConfig,
    CategoricalCEMPlanner,
    CEMConfig,
    CEMGoalPlanner,
    ExhaustiveConfig,
    ExhaustivePlanner,
    MPPIConfig,
    MPPIGoalPlanner,
    correlated_noise,
    shift_plan,
)

__all__ = [
    "GoalImageCost",
    "as_unit_float",
    "CEMConfig",
    "CEMGoalPlanner",
    "MPPIConfig",
    "MPPIGoalPlanner",
    "CategoricalCEMConfig",
    "CategoricalCEMPlanner",
    "ExhaustiveConfig",
    "ExhaustivePlanner",
    "correlated_noise",
    "shift_plan",
]

"""Goal-image MPC planners (VP²'s CEM and MPPI, categorical CEM, exhaustive search) on
TorchRL's ``MPCPlannerBase``, and the goal-image cost they minimise (``docs/planning.md``).

Submodules, imported on use: :mod:`~coco_rl.planning.minigrid_goal` (MiniGrid goal
reaching on held-out rooms), :mod:`~coco_rl.planning.metaworld_goal` (MetaWorld goals from
the scripted expert), :mod:`~coco_rl.planning.mpc` (the closed loop) and
:mod:`~coco_rl.planning.recipe` (``recipes/plan_worldmodel.py``).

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

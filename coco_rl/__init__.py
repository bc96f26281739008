"""coco_rl: TorchRL-native action-controllable video world models (CoCo).

The public names of the design (``DESIGN.md``, "Public names") are exported here. They
are imported on first use (module ``__getattr__``), so ``import coco_rl`` stays light: it
loads neither torch nor torchrl until a name is asked for.

Examples:
    >>> import coco_rl
    >>> from coco_rl import CoCoLoss, CoCoWorldModelEnv, MirrorAction
    >>> from coco_rl.objectives import CoCoLoss as defined
    >>> CoCoLoss is defined
    True
    >>> "CoCoWorldModelEnv" in dir(coco_rl) and "CoCoWorldModelEnv" in coco_rl.__all__
    True
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> the module that defines it (relative to this package)
_NAMES = {
    "CoCoWorldModelEnv": ".envs",
    "ZeroAction": ".transforms",
    "InverseAction": ".transforms",
    "MirrorAction": ".transforms",
    "MSC2Loss": ".objectives",
    "ASC2Loss": ".objectives",
    "CoCoLoss": ".objectives",
    "arc_branch": ".metrics",
    "arc_delta": ".metrics",
    "drift_energy": ".metrics",
    "evaluate_controllability": ".metrics",
    "make_mini_ssmb": ".data",
    "MiniSSMB": ".data",
    "GoalImageCost": ".planning",
    "CEMGoalPlanner": ".planning",
    "MPPIGoalPlanner": ".planning",
    "CategoricalCEMPlanner": ".planning",
    "ExhaustivePlanner": ".planning",
}
_SUBMODULES = ("actions", "data", "envs", "metrics", "models", "objectives", "planning", "rl", "training", "transforms")

__all__ = [*_NAMES, "actions", "metrics"]


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name], __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_NAMES) | set(_SUBMODULES))

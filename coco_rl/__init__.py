"""coco_rl: TorchRL-native action-controllable video world models (CoCo).

The public names of the design that exist so far are exported here; see README.md.
"""

from . import actions, metrics
from .data import MiniSSMB, make_mini_ssmb
from .metrics import arc_branch, arc_delta, drift_energy, evaluate_controllability
from .transforms import InverseAction, MirrorAction, ZeroAction

__version__ = "0.1.0"

__all__ = [
    "actions",
    "metrics",
    "MiniSSMB",
    "make_mini_ssmb",
    "arc_branch",
    "arc_delta",
    "drift_energy",
    "evaluate_controllability",
    "ZeroAction",
    "InverseAction",
    "MirrorAction",
]

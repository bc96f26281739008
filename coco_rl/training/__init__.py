"""Training of world models (the machinery behind ``recipes/``); the evaluations are in
:mod:`coco_rl.evaluation`."""

from .config import TrainConfig, parse_overrides
from .trainer import run

__all__ = ["TrainConfig", "parse_overrides", "run"]

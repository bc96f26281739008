"""Training and evaluation of world models (the machinery behind ``recipes/``)."""

from .config import TrainConfig, parse_overrides
from .evaluation import WorldModelPredictor, evaluate_world_model
from .trainer import run

__all__ = ["TrainConfig", "parse_overrides", "run", "WorldModelPredictor", "evaluate_world_model"]

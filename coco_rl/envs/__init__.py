"""Pixel environments in the data contract (MiniGrid; later MetaWorld and the world-model env)."""

from .minigrid import ENV_ID, CoCoMiniGridEnv, MiniGridState, mirror_state, next_state, render_state
from .minigrid_torchrl import MiniGridPixelEnv

__all__ = [
    "ENV_ID",
    "CoCoMiniGridEnv",
    "MiniGridState",
    "MiniGridPixelEnv",
    "mirror_state",
    "next_state",
    "render_state",
]

from .world_model_env import CoCoWorldModelEnv  # noqa: E402  (needs the models package)

__all__ += ["CoCoWorldModelEnv"]

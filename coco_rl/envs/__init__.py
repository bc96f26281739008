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

# MetaWorld needs the optional ``metaworld`` extra (metaworld, mujoco): imported on first use
_LAZY = {"MetaWorldPixelEnv": "metaworld", "MetaWorldExpertPolicy": "metaworld"}
__all__ += list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

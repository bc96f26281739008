"""Pixel environments in the data contract: MiniGrid (pixel and batched pure-state envs), MetaWorld, the world-model env."""

from .minigrid import ENV_ID, CoCoMiniGridEnv, MiniGridState, mirror_state, next_state, render_state
from .minigrid_state import MiniGridStateEnv
from .minigrid_torchrl import MiniGridPixelEnv

__all__ = [
    "ENV_ID",
    "CoCoMiniGridEnv",
    "MiniGridState",
    "MiniGridPixelEnv",
    "MiniGridStateEnv",
    "mirror_state",
    "next_state",
    "render_state",
]

# Imported on first use. MetaWorld needs the optional ``metaworld`` extra (metaworld, mujoco);
# the world-model env needs the models package, whose checkpoints import coco_rl.data, which
# imports this package: importing it here would make ``import coco_rl.models`` circular.
_LAZY = {
    "CoCoWorldModelEnv": "world_model_env",
    "MetaWorldPixelEnv": "metaworld",
    "MetaWorldExpertPolicy": "metaworld",
}
__all__ += list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))

"""Model-based and model-free RL on pixels with TorchRL parts: DrQ-v2 and MBPO with the world model.

* :mod:`~coco_rl.rl.augment`: :class:`RandomShift`, DrQ-v2's augmentation as a ``Transform``;
* :mod:`~coco_rl.rl.env`: the MetaWorld env of the recipes (:func:`make_metaworld_env`),
  :class:`SuccessBonus`, :class:`HistoryStack`;
* :mod:`~coco_rl.rl.replay`: episodes in the data contract, the agent's frame-stacked
  ``n``-step batches, the world model's clips, checkpointing of buffers;
"""

from .augment import RandomShift
from .config import RLConfig, parse_overrides
from .drqv2 import DrQV2Agent, DrQV2Config, linear_std
from .mbpo import MBPOConfig, WorldModelLearner
from .env import HistoryStack, SuccessBonus, make_metaworld_env, metaworld_env_fn
from .replay import EpisodeWriter, NStepFrameStack, frame_buffer, make_storage, slice_buffer, transition_buffer

__all__ = [
    "RandomShift",
    "RLConfig",
    "parse_overrides",
    "run",
    "DrQV2Agent",
    "DrQV2Config",
    "linear_std",
    "MBPOConfig",
    "WorldModelLearner",
    "HistoryStack",
    "SuccessBonus",
    "make_metaworld_env",
    "metaworld_env_fn",
    "EpisodeWriter",
    "NStepFrameStack",
    "frame_buffer",
    "make_storage",
    "slice_buffer",
    "transition_buffer",
]


def run(cfg):
    """Train one run (:func:`coco_rl.rl.runner.run`)."""
    from .runner import run as _run

    return _run(cfg)

"""Model-free and model-based RL on pixels from TorchRL parts: DrQ-v2, and MBPO with the world model.

* :mod:`~coco_rl.rl.augment`: :class:`RandomShift`, DrQ-v2's augmentation as a ``Transform``;
* :mod:`~coco_rl.rl.env`: the MetaWorld env of the recipes (:func:`make_metaworld_env`: action
  repeat, :class:`SuccessBonus`, ``CatFrames``) and :class:`HistoryStack` (frame stacks kept
  in the TensorDict, for the world-model env);
* :mod:`~coco_rl.rl.replay`: episodes in the data contract (:class:`EpisodeWriter`), the
  agent's frame-stacked ``n``-step batches (:class:`NStepFrameStack`), the world model's
  clips, saving and loading storages;
* :mod:`~coco_rl.rl.drqv2`: :class:`DrQV2Agent` (``ConvNet`` / ``MLP``, ``TD3Loss``,
  ``AdditiveGaussianModule``, ``SoftUpdate``) and :class:`DrQV2Config`;
* :mod:`~coco_rl.rl.mbpo`: :class:`WorldModelLearner` (training on the real buffer,
  imagination under the actor) and :class:`MBPOConfig`;
* :mod:`~coco_rl.rl.config`, :mod:`~coco_rl.rl.runner`: :class:`RLConfig` and the resumable
  loop of ``recipes/mbpo_metaworld.py`` over TorchRL's ``Collector``;
* shared with the main job: the world-model and tokenizer update steps (:mod:`coco_rl.optim`) and
  the resumable train state (:mod:`coco_rl.train_state`).

See ``docs/rl.md``.
"""

from .augment import RandomShift
from .config import RLConfig, parse_overrides
from .drqv2 import DrQV2Agent, DrQV2Config, linear_std
from .env import HistoryStack, SuccessBonus, make_metaworld_env, metaworld_env_fn
from .mbpo import MBPOConfig, WorldModelLearner
from .replay import EpisodeWriter, NStepFrameStack, frame_buffer, make_storage, slice_buffer, transition_buffer
from .runner import run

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

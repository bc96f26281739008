"""TorchRL wrapper of :class:`~coco_rl.envs.minigrid.CoCoMiniGridEnv` in the data contract.

Observations are ``pixels`` ``[3, 64, 64]`` uint8 (channels first); actions are one-hot
over ``(left, right, forward, noop)`` (:data:`coco_rl.actions.MINIGRID`).

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from coco_rl.envs import MiniGridPixelEnv
    >>> env = MiniGridPixelEnv()
    >>> check_env_specs(env, seed=0)
    >>> td = env.rollout(5)
    >>> td["pixels"].shape, td["action"].shape
    (torch.Size([5, 3, 64, 64]), torch.Size([5, 4]))
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from ..actions import MINIGRID
from .minigrid import MINIGRID_ACTIONS, CoCoMiniGridEnv

__all__ = ["MiniGridPixelEnv"]


class MiniGridPixelEnv(EnvBase):
    """A single :class:`CoCoMiniGridEnv` with pixel observations and one-hot actions.

    Args:
        device: where the output tensors live.
        **env_kwargs: passed to :class:`CoCoMiniGridEnv` (``max_steps``, ``max_walls``, ...).
    """

    def __init__(self, *, device=None, **env_kwargs):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.env = CoCoMiniGridEnv(**env_kwargs)
        side = self.env.width * self.env.render_tile
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, (3, side, side), dtype=torch.uint8, device=self.device),
            shape=(),
        )
        self.action_spec = OneHot(MINIGRID.n, dtype=torch.long, device=self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            shape=(),
        )
        self._next_seed: int | None = None

    def _pixels(self) -> torch.Tensor:
        frame = self.env.render()  # (H, W, 3)
        return torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1))).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed, self._next_seed = self._next_seed, None
        self.env.reset(seed=seed)
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        return TensorDict(
            pixels=self._pixels(), done=false, terminated=false.clone(), truncated=false.clone()
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        MINIGRID.validate(action, "onehot")
        idx = int(action.long().argmax(-1))
        _, reward, terminated, truncated, _ = self.env.step(MINIGRID_ACTIONS[idx])
        term = torch.tensor([bool(terminated)], device=self.device)
        trunc = torch.tensor([bool(truncated)], device=self.device)
        return TensorDict(
            pixels=self._pixels(),
            reward=torch.tensor([float(reward)], device=self.device),
            done=term | trunc,
            terminated=term,
            truncated=trunc,
        )

    def _set_seed(self, seed: int | None) -> None:
        # gymnasium seeds through reset; the next reset consumes it
        self._next_seed = seed

"""The MetaWorld env of the RL recipes and the two transforms it adds.

:func:`make_metaworld_env` builds the peers' setting (iVideoGPT's MBPO and DrQ-v2 on
MetaWorld): the ``corner`` camera at 64x64, an action repeat of 2 inside the env (one
render per agent step), 100 agent steps per episode, a +10 reward on every step that
succeeds (:class:`SuccessBonus`) and a stack of the last 3 frames for the policy
(TorchRL's ``CatFrames`` on ``pixels``, written to ``pixels_stack``: ``[9, H, W]``,
channels of the oldest frame first).

``pixels`` stays the single frame of the data contract, so what the collector writes to
the replay buffer is the contract; the buffers drop ``pixels_stack`` and rebuild it
when they sample (:class:`~coco_rl.rl.replay.NStepFrameStack`).

The world-model env is stacked by :class:`HistoryStack` instead of ``CatFrames``:
``CatFrames`` keeps the stack in buffers inside the transform, shaped by the first batch
it sees and refilled with copies of the reset frame, while imagined rollouts start from
real observations whose previous frames must fill the stack, and every call may bring
another batch size (``CoCoWorldModelEnv`` has ``batch_size=()``). :class:`HistoryStack`
keeps the stack in the TensorDict, as the world-model env keeps its own state: the next
stack is the previous one shifted by a frame, with the new frame appended.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.rl.env import HistoryStack
    >>> stack = HistoryStack(3)
    >>> prev = TensorDict(pixels_stack=torch.arange(9.).view(9, 1, 1).expand(9, 2, 2), batch_size=[])
    >>> nxt = TensorDict(pixels=torch.full((3, 2, 2), 9.), batch_size=[])
    >>> stack._step(prev, nxt)["pixels_stack"][:, 0, 0].tolist()   # the oldest frame out, the new one in
    [3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 9.0, 9.0]
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs import CatFrames, Compose, EnvBase, Transform, TransformedEnv

__all__ = ["PIXELS", "STACK", "SuccessBonus", "HistoryStack", "make_metaworld_env", "metaworld_env_fn"]

PIXELS = "pixels"
"""The single frame of the data contract."""
STACK = "pixels_stack"
"""The policy's input: the last ``frame_stack`` frames concatenated on channels."""


class SuccessBonus(Transform):
    """Adds ``bonus`` to the reward of every step whose ``success`` flag is set (the peers' +10).

    Args:
        bonus: added to ``reward`` where ``success`` is true.
        reward_key, success_key: the entries of the step output it reads.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from coco_rl.rl.env import SuccessBonus
        >>> nxt = TensorDict(reward=torch.tensor([[1.0], [2.0]]), success=torch.tensor([[True], [False]]), batch_size=[2])
        >>> SuccessBonus(10.0)._step(None, nxt)["reward"].flatten().tolist()
        [11.0, 2.0]
    """

    def __init__(self, bonus: float = 10.0, reward_key: NestedKey = "reward", success_key: NestedKey = "success"):
        super().__init__(in_keys=[reward_key], out_keys=[reward_key])
        self.bonus = float(bonus)
        self.reward_key = reward_key
        self.success_key = success_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.reward_key)
        success = next_tensordict.get(self.success_key)
        next_tensordict.set(self.reward_key, reward + self.bonus * success.to(reward.dtype))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # resets carry no reward

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On a batch of transitions: the bonus on ``("next", reward)`` from ``("next", success)``."""
        nxt = tensordict.get("next")
        self._step(tensordict, nxt)
        return tensordict


class HistoryStack(Transform):
    """A frame stack kept in the TensorDict: ``out_key`` at ``t + 1`` is ``out_key`` at ``t``
    without its oldest frame, followed by ``in_key`` at ``t + 1`` (concatenated on ``dim``).

    At reset the stack is taken from the reset input when it carries one of the right
    shape (real context frames), else the reset frame is repeated ``n`` times (``CatFrames``'s
    ``"same"`` padding).

    Args:
        n: frames per stack.
        in_key: the single frame (``[..., 3, H, W]``).
        out_key: the stack (``[..., 3 n, H, W]``).
        dim: the concatenation dimension (negative: channels, -3).
    """

    def __init__(self, n: int, in_key: NestedKey = PIXELS, out_key: NestedKey = STACK, dim: int = -3):
        if int(n) < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if dim >= 0:
            raise ValueError(f"dim must be negative (batch-size independent), got {dim}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.n = int(n)
        self.dim = int(dim)

    def _stack_of(self, frame: torch.Tensor) -> torch.Tensor:
        return torch.cat([frame] * self.n, self.dim)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        frame = tensordict_reset.get(self.in_keys[0])
        given = None if tensordict is None else tensordict.get(self.out_keys[0], None)
        want = self._stack_of(frame).shape
        stack = given.to(frame.device) if given is not None and given.shape == want else self._stack_of(frame)
        tensordict_reset.set(self.out_keys[0], stack)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        frame = next_tensordict.get(self.in_keys[0])
        prev = tensordict.get(self.out_keys[0], None)
        if prev is None:
            raise KeyError(f"HistoryStack: the step input has no {self.out_keys[0]!r}; reset the env, or put the "
                           f"stack of the context frames there ([..., {self.n} * C, H, W])")
        d = frame.shape[self.dim]
        keep = prev.narrow(self.dim, d, prev.shape[self.dim] - d)
        next_tensordict.set(self.out_keys[0], torch.cat([keep, frame.to(prev.dtype)], self.dim))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # the stack needs the previous step: _step and _reset write it

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_keys[0]]
        if isinstance(spec, Bounded):
            low = torch.cat([spec.space.low] * self.n, self.dim)
            high = torch.cat([spec.space.high] * self.n, self.dim)
            out = Bounded(low, high, low.shape, dtype=spec.dtype, device=spec.device)
        else:
            out = spec.clone()
            shape = list(spec.shape)
            shape[self.dim] *= self.n
            out.shape = torch.Size(shape)
        observation_spec[self.out_keys[0]] = out
        return observation_spec


def make_metaworld_env(
    task: str,
    *,
    seed: int | None = None,
    action_repeat: int = 2,
    episode_steps: int = 100,
    frame_stack: int = 3,
    image_size: int = 64,
    success_bonus: float = 10.0,
    camera: str = "corner",
    device: torch.device | str | None = None,
) -> EnvBase:
    """A MetaWorld task as the RL recipes see it: pixels and MetaWorld's ``state`` (the
    experts read it), ``action_repeat`` simulator steps per agent step, ``episode_steps``
    agent steps per episode, the success bonus, and ``pixels_stack`` for the policy.

    Examples:
        >>> import pytest; _ = pytest.importorskip("metaworld")
        >>> from coco_rl.rl import make_metaworld_env
        >>> env = make_metaworld_env("reach", seed=0, episode_steps=3)
        >>> td = env.rollout(5)
        >>> td["pixels"].shape, td["pixels_stack"].shape, td.batch_size
        (torch.Size([3, 3, 64, 64]), torch.Size([3, 9, 64, 64]), torch.Size([3]))
        >>> env.close()
    """
    from ..envs.metaworld import MetaWorldPixelEnv

    base = MetaWorldPixelEnv(task, seed=seed, image_size=image_size, max_steps=episode_steps,
                             action_repeat=action_repeat, camera=camera, device=device)
    return TransformedEnv(base, Compose(
        SuccessBonus(success_bonus),
        CatFrames(N=frame_stack, dim=-3, in_keys=[PIXELS], out_keys=[STACK]),
    ))


def metaworld_env_fn(task: str, **kwargs) -> functools.partial:
    """A picklable constructor of :func:`make_metaworld_env` for multi-process and Ray collectors."""
    return functools.partial(make_metaworld_env, task, **kwargs)

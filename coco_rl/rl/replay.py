"""Replay buffers of the RL recipes: whole episodes in the data contract, sampled three ways.

The storage holds single transitions in the data contract (``pixels`` ``[3, H, W]`` uint8,
``action``, ``("next", "pixels" | "reward" | "done" | "terminated" | "truncated")``,
MetaWorld's ``state`` and ``("next", "success")`` where the source has them) plus
``episode`` (an id) and ``step`` (the index in the episode). :class:`EpisodeWriter`
writes an episode only once it is complete, time-contiguous, whatever the collector's
interleaving of workers (DrQ-v2 too stores finished episodes only). Three
TorchRL replay buffers share one storage, each with its own sampler:

* :func:`transition_buffer`, the agent's batches: ``SliceSampler`` slices of
  ``frame_stack - 1 + n_step`` transitions inside an episode, turned by
  :class:`NStepFrameStack` into one transition each: the frame stack at ``t``, the
  ``n``-step discounted reward (TorchRL's ``MultiStep``; ``steps_to_next_obs`` tells the
  TD(0) estimator to discount by ``gamma ** n``) and the stack at ``t + n``;
* :func:`slice_buffer`, the world model's ``[B, T]`` clips (``batch_time`` layout, as the
  trainer's);
* a plain ``RandomSampler`` buffer for the tokenizer's frames (:mod:`coco_rl.rl.mbpo`).

Storing single frames and stacking at sampling time keeps a transition at two frames
instead of ``2 * frame_stack``. The price, shared with TorchRL's own
``CatFrames.make_rb_transform_and_sampler``: a slice must fit inside its episode, so the
first ``frame_stack - 1`` steps of an episode are never the ``t`` of a batch (DrQ-v2 pads
them with the first frame), and neither are the last ``n_step - 1`` (as in DrQ-v2).

Examples:
    >>> import torch
    >>> from coco_rl.rl.replay import EpisodeWriter, make_storage, transition_buffer
    >>> from coco_rl.rl.replay import toy_episode
    >>> storage = make_storage(100)
    >>> writer = EpisodeWriter(storage)
    >>> writer.add_episodes(toy_episode(10, batch=2))        # two 10-step episodes
    20
    >>> batch = transition_buffer(storage, batch_size=4, frame_stack=3, n_step=3, gamma=0.5).sample()
    >>> batch["pixels_stack"].shape, batch["next", "pixels_stack"].shape, batch["steps_to_next_obs"].tolist()
    (torch.Size([4, 9, 8, 8]), torch.Size([4, 9, 8, 8]), [3, 3, 3, 3])
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, MultiStep, RandomSampler, SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.storages import Storage
from torchrl.envs import Transform

from ..data.storage import load_memmap_checked
from ..io import read_json, write_json
from .env import PIXELS, STACK

__all__ = [
    "STORE_KEYS",
    "make_storage",
    "EpisodeWriter",
    "NStepFrameStack",
    "transition_buffer",
    "slice_buffer",
    "frame_buffer",
    "save_storage",
    "load_storage",
    "toy_episode",
]

STORE_KEYS: tuple[NestedKey, ...] = (
    PIXELS, "action", "state",
    ("next", PIXELS), ("next", "state"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
    ("next", "truncated"), ("next", "success"),
)
"""What a transition keeps in storage (the keys a source lacks are skipped); the frame stacks are rebuilt."""
_DONE_KEYS = ("done", "terminated", "truncated")


def make_storage(capacity: int, device: torch.device | str | None = None) -> LazyTensorStorage:
    """A TorchRL ``LazyTensorStorage`` of ``capacity`` transitions (shapes from the first write)."""
    if int(capacity) < 1:
        raise ValueError(f"capacity must be positive, got {capacity}")
    return LazyTensorStorage(int(capacity), device=device if device is not None else "cpu")


class EpisodeWriter:
    """Writes complete episodes into a storage, each contiguous, with ``episode`` and ``step``.

    Collector batches (``[T]``, or ``[workers, T]`` from a multi-process collector) go to
    :meth:`extend`: transitions wait per trajectory (``("collector", "traj_ids")``) until
    the one whose ``("next", "done")`` is set arrives, then the episode is written. Whole
    episodes (demonstrations, imagined rollouts) go to :meth:`add_episodes`.

    Args:
        storage: the storage to fill (shared with the sampling buffers).
        keys: the entries kept per transition (those a batch lacks are skipped).
        traj_key: the collector's trajectory id.
    """

    def __init__(self, storage: Storage, keys: Sequence[NestedKey] = STORE_KEYS,
                 traj_key: NestedKey = ("collector", "traj_ids")):
        # a buffer of its own for writing (RoundRobinWriter); the samplers only read the storage
        self.buffer = TensorDictReplayBuffer(storage=storage, batch_size=1)
        self.keys = tuple(keys)
        self.traj_key = traj_key
        self.next_episode = 0
        self._pending: dict[tuple[int, int], list[TensorDictBase]] = {}

    @property
    def storage(self) -> Storage:
        return self.buffer._storage

    @property
    def pending(self) -> int:
        """Transitions of unfinished episodes held back."""
        return sum(td.shape[0] for parts in self._pending.values() for td in parts)

    @property
    def write_count(self) -> int:
        return self.buffer.write_count

    def add_episodes(self, episodes: TensorDictBase) -> int:
        """Write complete episodes ``[T]`` or ``[E, T]``; returns the transitions written."""
        if episodes.ndim == 1:
            episodes = episodes.unsqueeze(0)
        if episodes.ndim != 2:
            raise ValueError(f"episodes must be [T] or [E, T], got batch_size {tuple(episodes.batch_size)}")
        e, t = episodes.shape
        if e * t == 0:
            return 0
        td = episodes.select(*self.keys, strict=False).clone()
        ids = torch.arange(self.next_episode, self.next_episode + e, device=td.device)
        td.set("episode", ids[:, None].expand(e, t).clone())
        td.set("step", torch.arange(t, device=td.device).expand(e, t).clone())
        self.next_episode += e
        self.buffer.extend(td.reshape(-1))
        return e * t

    def extend(self, batch: TensorDictBase) -> int:
        """Take a collector batch; returns the transitions of the episodes it completed."""
        if batch.ndim not in (1, 2):
            raise ValueError(f"collector batches are [T] or [workers, T], got batch_size {tuple(batch.batch_size)}")
        rows = batch.shape[0] if batch.ndim == 2 else 1
        flat = batch.reshape(-1)  # [workers, T] -> worker-major: each worker's steps stay in time order
        ids = flat.get(self.traj_key).reshape(-1)
        done = flat.get(("next", "done")).reshape(-1)
        n = ids.shape[0]
        if n == 0:
            return 0
        # trajectory ids are per worker on some backends (Ray): a run is keyed by (row, id)
        row = torch.arange(rows, device=ids.device).repeat_interleave(n // rows)
        change = torch.ones(n, dtype=torch.bool, device=ids.device)
        change[1:] = (ids[1:] != ids[:-1]) | (row[1:] != row[:-1])
        starts = change.nonzero().squeeze(-1)
        ends = torch.cat([starts[1:], starts.new_tensor([n])])
        # one host sync per batch for the run boundaries (a handful of runs, not per step)
        runs = zip(starts.tolist(), ends.tolist(), row[starts].tolist(), ids[starts].tolist(), done[ends - 1].tolist())
        written = 0
        for s, e, r, tid, finished in runs:
            key = (r, tid)
            self._pending.setdefault(key, []).append(flat[s:e].select(*self.keys, strict=False))
            if finished:
                written += self.add_episodes(torch.cat(self._pending.pop(key), 0))
        return written

    def state_dict(self) -> dict:
        return {"next_episode": self.next_episode}

    def load_state_dict(self, state: dict) -> None:
        self.next_episode = int(state["next_episode"])


class NStepFrameStack(Transform):
    """``[B, frame_stack - 1 + n_step]`` slices -> ``[B]`` frame-stacked ``n``-step transitions.

    For the transition at ``t`` (slice position ``frame_stack - 1``): ``out_key`` is the
    stack of frames ``t - frame_stack + 1 .. t`` (concatenated on channels, oldest first,
    as TorchRL's ``CatFrames`` stacks them); ``("next", "reward")`` is
    ``sum_k gamma^k r_{t+k}`` over ``k < n`` and ``steps_to_next_obs`` is ``n`` (TorchRL's
    ``MultiStep``); ``("next", out_key)`` is the stack at ``t + n`` and ``("next", in_key)``
    the frame ``t + n``; the done flags are those of the window (any of its steps:
    ``MultiStep`` leaves the ones of ``t``).

    The stacks are read at the two slice positions that need them instead of unfolding
    the whole slice with ``CatFrames``: a slice never crosses an episode boundary, so no
    padding is needed, and ``CatFrames``' unfolding of a 256 x 5 slice batch of 64 x 64
    frames took 3 to 4 s on 2 CPU cores (the slicing: under a millisecond; equality with
    ``CatFrames`` is tested). ``MultiStep`` only sees the reward and done entries, so it
    gathers no frames it would throw away.

    Args:
        frame_stack: frames per stack.
        n_step: steps of the return.
        gamma: discount.
        in_key, out_key: the single frame and the stack.

    Examples:
        >>> from coco_rl.rl.replay import NStepFrameStack, toy_episode
        >>> out = NStepFrameStack(frame_stack=2, n_step=2, gamma=0.5)(toy_episode(6, batch=1)[:, 2:5])  # t = 3
        >>> out["pixels_stack"][0, ::3, 0, 0].tolist(), out["next", "reward"].item(), out["next", "pixels"][0, 0, 0, 0].item()
        ([2, 3], 5.0, 5)
    """

    def __init__(self, frame_stack: int = 3, n_step: int = 3, gamma: float = 0.99,
                 in_key: NestedKey = PIXELS, out_key: NestedKey = STACK):
        if int(frame_stack) < 1 or int(n_step) < 1:
            raise ValueError(f"frame_stack and n_step must be >= 1, got {frame_stack}, {n_step}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        super().__init__(in_keys=[in_key, ("next", in_key)], out_keys=[out_key, ("next", out_key)])
        self.frame_stack, self.n_step, self.gamma = int(frame_stack), int(n_step), float(gamma)
        self.slice_len = self.frame_stack - 1 + self.n_step
        self._multistep = MultiStep(gamma=self.gamma, n_steps=self.n_step)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = tensordict
        if td.ndim == 1:
            td = td.reshape(-1, self.slice_len)
        if td.ndim != 2 or td.shape[-1] != self.slice_len:
            raise ValueError(f"NStepFrameStack takes [B, {self.slice_len}] slices (frame_stack - 1 + n_step), "
                             f"got batch_size {tuple(tensordict.batch_size)}")
        k, a, end = self.frame_stack, self.frame_stack - 1, self.slice_len - 1
        in_key, next_key = self.in_keys
        out_key, next_out = self.out_keys
        returns = self._multistep(td.select(("next", "reward"), *[("next", d) for d in _DONE_KEYS], strict=False))
        out = td[:, a].clone(False)
        frames, next_frames = td.get(in_key), td.get(next_key)
        out.set(out_key, frames[:, :k].flatten(1, 2))  # (B, k * C, H, W): frames t-k+1 .. t
        out.set(next_out, next_frames[:, end - k + 1 :].flatten(1, 2))  # frames t+n-k+1 .. t+n
        out.set(next_key, next_frames[:, end])
        out.set(("next", "reward"), returns.get(("next", "reward"))[:, a])
        out.set("steps_to_next_obs", returns.get("steps_to_next_obs")[:, a])
        window = td.get("next")[:, a : a + self.n_step]
        for key in _DONE_KEYS:
            flag = window.get(key, None)
            if flag is not None:
                out.set(("next", key), flag.any(1))
        return out

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("NStepFrameStack is a replay-buffer transform (it needs whole slices), not an env transform")


def transition_buffer(storage: Storage, batch_size: int, frame_stack: int, n_step: int, gamma: float,
                      *, pixels_key: NestedKey = PIXELS, stack_key: NestedKey = STACK) -> TensorDictReplayBuffer:
    """The agent's buffer over ``storage``: ``sample()`` gives ``[batch_size]`` frame-stacked
    ``n``-step transitions (:class:`NStepFrameStack`)."""
    transform = NStepFrameStack(frame_stack, n_step, gamma, pixels_key, stack_key)
    sampler = SliceSampler(slice_len=transform.slice_len, traj_key="episode", strict_length=True,
                           output_layout="batch_time")
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=int(batch_size) * transform.slice_len,
                                  transform=transform)


def slice_buffer(storage: Storage, batch_size: int, slice_len: int) -> TensorDictReplayBuffer:
    """``[batch_size, slice_len]`` clips inside episodes (the world model's batches; no cached
    trajectory table: the storage grows)."""
    if int(slice_len) < 1 or int(batch_size) < 1:
        raise ValueError(f"batch_size and slice_len must be positive, got {batch_size}, {slice_len}")
    sampler = SliceSampler(slice_len=int(slice_len), traj_key="episode", strict_length=True, output_layout="batch_time")
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=int(batch_size) * int(slice_len))


def frame_buffer(storage: Storage, batch_size: int) -> TensorDictReplayBuffer:
    """Uniformly drawn transitions (the tokenizer's frames)."""
    return TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=int(batch_size))


def save_storage(writer: EpisodeWriter, folder: str | os.PathLike) -> None:
    """Write the storage of ``writer`` oldest first (memmap) with the writer's counters into
    ``folder`` (inside an atomic checkpoint directory)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    storage = writer.storage
    n = len(storage)
    if n:
        capacity = storage.max_size
        cursor = writer.write_count % capacity if n == capacity else 0
        order = torch.cat([torch.arange(cursor, n), torch.arange(0, cursor)])
        storage.get(order).memmap_(folder / "data")
    write_json(folder / "buffer.json", {"n": n, "capacity": storage.max_size, "writer": writer.state_dict()})


def load_storage(writer: EpisodeWriter, folder: str | os.PathLike) -> int:
    """Refill an empty ``writer``'s storage from :func:`save_storage`'s folder (no unpickling);
    returns the transitions loaded."""
    folder = Path(folder)
    meta = read_json(folder / "buffer.json", what="replay buffer")
    if len(writer.storage):
        raise ValueError(f"load_storage fills an empty storage; this one holds {len(writer.storage)} transitions")
    if meta["n"] > writer.storage.max_size:
        raise ValueError(f"{folder} holds {meta['n']} transitions, more than this storage's capacity "
                         f"{writer.storage.max_size}: resume with the same capacity")
    if meta["n"]:
        writer.buffer.extend(load_memmap_checked(folder / "data").to_tensordict())
    writer.load_state_dict(meta["writer"])
    return meta["n"]


def toy_episode(steps: int, batch: int | None = None, size: int = 8, action_dim: int = 4) -> TensorDict:
    """A random episode (``[steps]``, or ``[batch, steps]``) in the data contract, for examples and tests:
    frame ``i`` is filled with ``i``, reward ``i`` at step ``i``, truncated at the last step."""
    lead = () if batch is None else (batch,)
    frames = torch.arange(steps + 1, dtype=torch.uint8).view(steps + 1, 1, 1, 1).expand(*lead, steps + 1, 3, size, size)
    flag = torch.zeros(*lead, steps, 1, dtype=torch.bool)
    end = flag.clone()
    end[..., -1, :] = True
    nxt = TensorDict({PIXELS: frames[..., 1:, :, :, :].clone(), "reward": torch.arange(steps, dtype=torch.float32).expand(*lead, steps)[..., None].clone(),
                      "done": end, "terminated": flag, "truncated": end.clone()}, batch_size=[*lead, steps])
    return TensorDict({PIXELS: frames[..., :-1, :, :, :].clone(), "action": torch.rand(*lead, steps, action_dim) * 2 - 1,
                       "next": nxt}, batch_size=[*lead, steps])

"""``MiniGridStateEnv``: the true MiniGrid dynamics as a batched, pure-state TorchRL env.

The state (layout, agent position and direction) travels in the TensorDict, every step
is :func:`~coco_rl.envs.minigrid.next_state` and every frame
:func:`~coco_rl.envs.minigrid.render_state`, computed for a whole batch at once with
tensor ops. Like :class:`~coco_rl.envs.CoCoWorldModelEnv` it has ``batch_size=()`` and
accepts any leading batch shape, so the goal-image planners of :mod:`coco_rl.planning`
run on it unchanged: it is the "true simulator" against which a world model is judged
(same planner, same budget). With one row it is also the real env of a closed-loop run.

=================  ====================  ===============================================
key                shape / dtype         meaning
=================  ====================  ===============================================
``pixels``         ``[3, 64, 64]`` uint8  ``render_state`` of the state, channels first
``layout``         ``[8, 8]`` uint8       cell codes ``[y, x]`` (FLOOR, WALL, GOAL, OBSTACLE)
``agent_pos``      ``[2]`` int64          ``(x, y)``
``agent_dir``      ``[1]`` int64          0 east, 1 south, 2 west, 3 north
=================  ====================  ===============================================

Actions are one-hot over ``(left, right, forward, noop)`` (:data:`coco_rl.actions.MINIGRID`).
Pure state: by default the GOAL tile is a floor tile here and the env never terminates;
with ``terminate_on_goal=True`` a step onto it sets ``terminated`` (MiniGrid's own rule: its
episodes end there). Reward is 0. ``reset`` with the state keys in the TensorDict starts
from that state (:meth:`MiniGridStateEnv.start` builds it from
:class:`~coco_rl.envs.minigrid.MiniGridState` objects); without them it draws rooms from
:class:`~coco_rl.envs.minigrid.CoCoMiniGridEnv` (seeded by ``set_seed``).

Examples:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from coco_rl.envs import CoCoMiniGridEnv, MiniGridStateEnv, next_state, render_state
    >>> env = MiniGridStateEnv()
    >>> check_env_specs(env, seed=0)
    >>> room = CoCoMiniGridEnv()
    >>> _ = room.reset(seed=3)
    >>> state = room.get_state()
    >>> start = env.start([state, state])                        # a batch of 2
    >>> start["action"] = torch.eye(4, dtype=torch.long)[[2, 1]] # forward, right
    >>> out = env.step(start)["next"]
    >>> after = next_state(state, 2)
    >>> out["agent_pos"][0].tolist() == list(after.agent_pos)
    True
    >>> bool((out["pixels"][0] == torch.from_numpy(render_state(after)).permute(2, 0, 1)).all())
    True
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from ..actions import MINIGRID
from .minigrid import GOAL, OBSTACLE, WALL, CoCoMiniGridEnv, MiniGridState, _build_sprites

__all__ = ["MiniGridStateEnv", "render_batch", "cells_ahead", "STATE_KEYS"]

STATE_KEYS = ("layout", "agent_pos", "agent_dir")
"""The keys that determine a row's state (``pixels`` follows from them)."""

# MiniGrid directions: 0 east (+x), 1 south (+y), 2 west, 3 north (as in coco_rl.envs.minigrid)
_DIR_VEC = torch.tensor([[1, 0], [0, 1], [-1, 0], [0, -1]])
_SPRITE_CACHE: dict[tuple[int, str], torch.Tensor] = {}


def cells_ahead(layout: torch.Tensor, pos: torch.Tensor, direction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cell each agent faces and what is there, for a batch of rows.

    ``layout [N, S, S]`` (``layout[y, x]``), ``pos [N, 2]`` (x, y), ``direction [N]`` ->
    ``ahead [N, 2]`` (x, y) and its cell code ``[N]`` (read at the position clamped to the
    room: every room has an outer wall, so that only matters for malformed rooms).

    Examples:
        >>> layout = torch.zeros(1, 4, 4, dtype=torch.uint8); layout[0, 1, 2] = 1   # a wall at (x=2, y=1)
        >>> ahead, cell = cells_ahead(layout, torch.tensor([[1, 1]]), torch.tensor([0]))   # facing east
        >>> ahead.tolist(), cell.tolist()
        ([[2, 1]], [1])
    """
    size = layout.shape[-1]
    ahead = pos + _DIR_VEC.to(pos.device)[direction]
    rows = torch.arange(len(pos), device=pos.device)
    return ahead, layout[rows, ahead[:, 1].clamp(0, size - 1), ahead[:, 0].clamp(0, size - 1)]


def _sprites(tile: int, device: torch.device) -> torch.Tensor:
    key = (tile, str(device))
    if key not in _SPRITE_CACHE:
        # the very sprites render_state draws with, so frames match it byte for byte
        _SPRITE_CACHE[key] = torch.from_numpy(_build_sprites(tile)).to(device)
    return _SPRITE_CACHE[key]


def render_batch(layout: torch.Tensor, agent_pos: torch.Tensor, agent_dir: torch.Tensor, tile: int = 8) -> torch.Tensor:
    """Frames ``[B, 3, H*tile, W*tile]`` uint8 of states ``layout [B, H, W]``, ``agent_pos
    [B, 2]`` (x, y), ``agent_dir [B]``: ``render_state`` of every row, channels first.

    Examples:
        >>> import numpy as np
        >>> from coco_rl.envs.minigrid import MiniGridState, render_state
        >>> layout = np.zeros((8, 8), np.uint8); layout[0] = layout[-1] = layout[:, 0] = layout[:, -1] = 1
        >>> frame = render_batch(torch.from_numpy(layout)[None], torch.tensor([[2, 5]]), torch.tensor([3]))
        >>> ref = render_state(MiniGridState(layout, (2, 5), 3))
        >>> frame.shape, bool((frame[0].permute(1, 2, 0).numpy() == ref).all())
        (torch.Size([1, 3, 64, 64]), True)
    """
    b, h, w = layout.shape
    ids = layout.long() * 5  # sprite index: cell code * 5 (+ 1 + dir under the agent)
    rows = torch.arange(b, device=layout.device)
    ids[rows, agent_pos[:, 1], agent_pos[:, 0]] += 1 + agent_dir.reshape(b)
    tiles = _sprites(tile, layout.device)[ids]  # [B, H, W, t, t, 3]
    return tiles.permute(0, 5, 1, 3, 2, 4).reshape(b, 3, h * tile, w * tile)


class MiniGridStateEnv(EnvBase):
    """Batched pure-state MiniGrid: ``next_state`` dynamics, ``render_state`` frames.

    Args:
        size: grid side, outer wall included (frames are ``size * tile`` pixels wide).
        tile: pixels per cell.
        max_walls, max_obstacles: the room generator's parameters for resets without a
            state (as :class:`~coco_rl.envs.minigrid.CoCoMiniGridEnv`).
        terminate_on_goal: a step that moves the agent onto the GOAL tile sets ``terminated``
            and ``done``, as MiniGrid ends its episodes there (``False``: the tile is floor).
        device: where the tensors live.
    """

    def __new__(cls, *args, **kwargs):
        # batch-unlocked: any leading batch shape, like TorchRL's model-based envs
        return super().__new__(cls, *args, _batch_locked=False, **kwargs)

    def __init__(self, *, size: int = 8, tile: int = 8, max_walls: int = 2, max_obstacles: int = 3,
                 terminate_on_goal: bool = False, device=None):
        if size < 5:
            raise ValueError(f"size must be at least 5 (walls plus a 3x3 interior), got {size}")
        if tile < 1:
            raise ValueError(f"tile must be positive, got {tile}")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.size, self.tile = int(size), int(tile)
        self.terminate_on_goal = bool(terminate_on_goal)
        self._rooms = CoCoMiniGridEnv(size=size, max_walls=max_walls, max_obstacles=max_obstacles, tile=tile)
        self._next_seed: int | None = None
        dev, side = self.device, self.size * self.tile
        state = Composite(
            pixels=Bounded(0, 255, (3, side, side), dtype=torch.uint8, device=dev),
            layout=Bounded(0, 3, (self.size, self.size), dtype=torch.uint8, device=dev),
            agent_pos=Bounded(0, self.size - 1, (2,), dtype=torch.long, device=dev),
            agent_dir=Bounded(0, 3, (1,), dtype=torch.long, device=dev),
            shape=(),
        )
        self.observation_spec = state
        self.action_spec = OneHot(MINIGRID.n, dtype=torch.long, device=dev)
        self.reward_spec = Unbounded((1,), device=dev)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (1,), dtype=torch.bool, device=dev),
            shape=(),
        )

    # ------------------------------------------------------------------ states
    def start(self, states: MiniGridState | Sequence[MiniGridState]) -> TensorDict:
        """The TensorDict of one state (batch ``()``) or a list of states (batch ``[n]``):
        a valid first step for ``reset``, ``rollout(..., auto_reset=False)`` or a planner."""
        single = isinstance(states, MiniGridState)
        rows = [states] if single else list(states)
        if not rows:
            raise ValueError("start() needs at least one MiniGridState")
        for s in rows:
            if tuple(np.shape(s.layout)) != (self.size, self.size):
                raise ValueError(f"layout shape {np.shape(s.layout)} != ({self.size}, {self.size}) of this env")
        td = self._state_td(
            torch.as_tensor(np.stack([np.asarray(s.layout, np.uint8) for s in rows]), device=self.device),
            torch.tensor([list(s.agent_pos) for s in rows], dtype=torch.long, device=self.device),
            torch.tensor([[int(s.agent_dir)] for s in rows], dtype=torch.long, device=self.device),
        )
        return td[0] if single else td

    def states(self, tensordict: TensorDictBase) -> list[MiniGridState]:
        """The :class:`MiniGridState` of every row of ``tensordict`` (flattened)."""
        flat = tensordict.reshape(-1) if tensordict.batch_dims else tensordict.unsqueeze(0)
        layout, pos, d = (flat.get(k).cpu().numpy() for k in STATE_KEYS)
        return [MiniGridState(layout[i].copy(), (int(pos[i, 0]), int(pos[i, 1])), int(d[i, 0])) for i in range(len(layout))]

    def _state_td(self, layout: torch.Tensor, pos: torch.Tensor, d: torch.Tensor) -> TensorDict:
        b = layout.shape[0]
        false = torch.zeros((b, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            pixels=render_batch(layout, pos, d, self.tile), layout=layout, agent_pos=pos, agent_dir=d,
            done=false, terminated=false.clone(), truncated=false.clone(), batch_size=[b], device=self.device,
        )

    def _draw_rooms(self, n: int) -> list[MiniGridState]:
        out = []
        for _ in range(n):
            seed, self._next_seed = self._next_seed, None  # gymnasium seeds once; later resets continue its stream
            self._rooms.reset(seed=seed)
            out.append(self._rooms.get_state())
        return out

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else torch.Size([])
        if tensordict is not None and all(tensordict.get(k, None) is not None for k in STATE_KEYS):
            flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
            out = self._state_td(*(flat.get(k).to(self.device).clone() for k in STATE_KEYS))
        else:
            out = self.start(self._draw_rooms(max(1, batch.numel())))
        return out.reshape(batch) if len(batch) else out.squeeze(0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        action = flat.get("action").to(self.device)
        MINIGRID.validate(action, "onehot")
        a = action.argmax(-1)
        layout = flat.get("layout").to(self.device)
        pos = flat.get("agent_pos").to(self.device)
        d = flat.get("agent_dir").to(self.device).reshape(-1)
        # next_state, vectorised: 0 left, 1 right turn; 2 forward unless a wall or ball is ahead; 3 noop
        new_d = torch.where(a == 0, (d - 1) % 4, torch.where(a == 1, (d + 1) % 4, d))
        ahead, cell = cells_ahead(layout, pos, d)
        moved = (a == 2) & (cell != WALL) & (cell != OBSTACLE)
        new_pos = torch.where(moved[:, None], ahead, pos)
        out = self._state_td(layout.clone(), new_pos, new_d[:, None])
        if self.terminate_on_goal:
            on_goal = moved & (cell == GOAL)  # MiniGrid ends an episode on the step onto the tile
            out.set("terminated", on_goal[:, None])
            out.set("done", on_goal[:, None].clone())
        out.set("reward", torch.zeros((len(a), 1), device=self.device))
        return out.reshape(batch) if len(batch) else out.squeeze(0)

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = seed

"""MiniGrid goal reaching on held-out rooms: episodes ``(room, start pose, goal pose)`` whose
goal is given only as an image.

**Rooms.** Every room comes from Mini-SSMB's own generator and test-split seeds
(``MiniSSMBConfig(seed=data_seed).episode_seed("test", e)``: odd, never a training
seed), and a room whose layout equals a training room's (Mini-SSMB's ``_layout_key``) is
skipped, exactly as the Mini-SSMB generator skips it for its test split. ``split="val"``
draws them from the val seeds instead (``10**12`` and up), for choosing planner settings
without scoring the test rooms. The training
rooms are read from a Mini-SSMB folder (``data=``, exact) or regenerated from the first
``train_seeds`` training seeds (an upper bound: every training episode holds at least one
state, so ``n_train`` seeds cover them all). The start pose is the room's own (the pose
``reset`` gives, as in the Mini-SSMB test episode of that seed).

**Goals.** A pose ``(x, y, direction)`` ``min_distance`` to ``max_distance`` moves away
(breadth-first search over :func:`~coco_rl.envs.minigrid.next_state`, actions left,
right, forward; noop never helps), never on the GOAL tile (stepping onto it ends a
MiniGrid episode), and only where a shortest path avoids the GOAL tile too (the
distance with the tile removed equals the true one). The distance is drawn uniformly
among those the room offers, then the pose uniformly among those at that distance.
Success: the agent's pose equals the goal pose within ``step_limit`` steps (default
twice the distance). Episode ``i`` of seed ``s`` depends on ``(s, i)`` only, so
``episodes=3`` gives the first three episodes of ``episodes=20``.

Examples:
    >>> from coco_rl.planning.minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask
    >>> task = MiniGridGoalTask(MiniGridGoalConfig(episodes=2, seed=0, train_seeds=50))
    >>> ep = task.episode(0)
    >>> 3 <= ep.distance <= 8, ep.step_limit == 2 * ep.distance, tuple(ep.goal_image.shape)
    (True, True, (3, 64, 64))
    >>> ep.layout_seed % 2                          # a test-split seed
    1
    >>> task.reached(ep.goal, ep) and not task.reached(ep.start, ep)
    True
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..data.mini_ssmb import MiniSSMB, MiniSSMBConfig, _layout_key
from ..envs.minigrid import GOAL, CoCoMiniGridEnv, MiniGridState, next_state, render_state

__all__ = ["MiniGridGoalConfig", "GoalEpisode", "MiniGridGoalTask", "pose_distances", "shortest_path", "train_layout_keys"]

Pose = tuple[int, int, int]  # (x, y, direction)
_MOVES = (0, 1, 2)  # left, right, forward: noop (3) never shortens a path


@dataclass
class MiniGridGoalConfig:
    """Options of :class:`MiniGridGoalTask`."""

    episodes: int = 20
    """Episodes of the task."""
    seed: int = 0
    """Seed of the episodes (rooms, goals): episode ``i`` depends on ``(seed, i)`` only."""
    min_distance: int = 3
    """Fewest moves from the start to the goal pose."""
    max_distance: int = 8
    """Most moves from the start to the goal pose."""
    step_limit: int = 0
    """Steps allowed per episode (0: ``ceil(limit_factor * distance)``)."""
    limit_factor: float = 2.0
    """Step limit as a multiple of the goal's distance (when ``step_limit`` is 0)."""
    data: str = ""
    """A Mini-SSMB folder: its generator parameters and exact training rooms (empty: the next three fields)."""
    data_seed: int = 0
    """Base seed of the Mini-SSMB the models trained on (``MiniSSMBConfig.seed``)."""
    train_seeds: int = 6000
    """Training seeds whose rooms are excluded (an upper bound on the training episodes: ``n_train``)."""
    max_walls: int = 2
    max_obstacles: int = 3
    size: int = 8
    split: str = "test"
    """The Mini-SSMB split whose seeds give the rooms: ``test`` (reported figures) or ``val`` (choosing settings)."""


@dataclass
class GoalEpisode:
    """One goal-reaching episode."""

    index: int
    """Position in the task."""
    layout_seed: int
    """The Mini-SSMB seed of the room (of the ``split`` the config names)."""
    start: MiniGridState
    goal: MiniGridState
    distance: int
    """Fewest moves from ``start`` to ``goal`` (BFS)."""
    step_limit: int
    path: list[int] = field(default_factory=list)
    """One shortest action sequence (avoiding the GOAL tile)."""

    @property
    def goal_image(self) -> torch.Tensor:
        """``render_state(goal)`` as uint8 ``[3, H, W]``."""
        return _image(self.goal)

    @property
    def start_image(self) -> torch.Tensor:
        """``render_state(start)`` as uint8 ``[3, H, W]``."""
        return _image(self.start)

    def to_json(self) -> dict:
        return {
            "index": self.index, "layout_seed": self.layout_seed, "distance": self.distance,
            "step_limit": self.step_limit, "start_pose": [*self.start.agent_pos, self.start.agent_dir],
            "goal_pose": [*self.goal.agent_pos, self.goal.agent_dir], "path": list(self.path),
            "layout": self.start.layout.tolist(),
        }


def _image(state: MiniGridState) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(render_state(state).transpose(2, 0, 1)))


def _pose(state: MiniGridState) -> Pose:
    return (int(state.agent_pos[0]), int(state.agent_pos[1]), int(state.agent_dir))


def _bfs(layout: np.ndarray, start: Pose, avoid: tuple[int, ...] = ()) -> dict[Pose, tuple[int, Pose | None, int]]:
    """``pose -> (distance, parent pose, action from the parent)`` over poses reachable
    without entering a cell whose code is in ``avoid``."""
    seen: dict[Pose, tuple[int, Pose | None, int]] = {start: (0, None, -1)}
    queue = deque([start])
    while queue:
        pose = queue.popleft()
        d = seen[pose][0]
        state = MiniGridState(layout, (pose[0], pose[1]), pose[2])
        for a in _MOVES:
            nxt = _pose(next_state(state, a))
            if nxt in seen or int(layout[nxt[1], nxt[0]]) in avoid:
                continue
            seen[nxt] = (d + 1, pose, a)
            queue.append(nxt)
    return seen


def pose_distances(layout: np.ndarray, start: Pose, avoid: tuple[int, ...] = ()) -> dict[Pose, int]:
    """Fewest moves (left, right, forward) from pose ``start`` ``(x, y, dir)`` to every
    reachable pose, never entering a cell whose code is in ``avoid``.

    Examples:
        >>> layout = np.zeros((5, 5), np.uint8); layout[0] = layout[-1] = layout[:, 0] = layout[:, -1] = 1
        >>> d = pose_distances(layout, (1, 1, 0))
        >>> d[(1, 1, 1)], d[(1, 1, 2)], d[(2, 1, 0)], d[(3, 3, 1)]   # right; two turns; forward; 2 fwd, right, 2 fwd
        (1, 2, 1, 5)
    """
    return {p: v[0] for p, v in _bfs(np.asarray(layout), tuple(start), avoid).items()}


def shortest_path(layout: np.ndarray, start: Pose, goal: Pose, avoid: tuple[int, ...] = ()) -> list[int]:
    """One shortest action sequence from ``start`` to ``goal`` (``ValueError`` if unreachable)."""
    tree = _bfs(np.asarray(layout), tuple(start), avoid)
    goal = tuple(goal)
    if goal not in tree:
        raise ValueError(f"pose {goal} is unreachable from {tuple(start)} (avoiding cells {avoid})")
    path, pose = [], goal
    while tree[pose][1] is not None:
        path.append(tree[pose][2])
        pose = tree[pose][1]
    return path[::-1]


@functools.lru_cache(maxsize=8)
def _regenerated_train_keys(seed: int, seeds: int, size: int, max_walls: int, max_obstacles: int) -> frozenset[str]:
    cfg = MiniSSMBConfig(seed=seed, max_walls=max_walls, max_obstacles=max_obstacles, size=size)
    env = CoCoMiniGridEnv(size=size, max_walls=max_walls, max_obstacles=max_obstacles)
    keys = set()
    for e in range(seeds):
        env.reset(seed=cfg.episode_seed("train", e))
        keys.add(_layout_key(env.layout))
    return frozenset(keys)


def train_layout_keys(config: MiniGridGoalConfig) -> frozenset[str]:
    """The layout keys of the training rooms: from the Mini-SSMB folder ``config.data``
    (exact), else regenerated from the first ``config.train_seeds`` training seeds."""
    if config.data:
        train = MiniSSMB(config.data, "train", verify=False)
        layouts = train.data["state", "layout"]
        firsts = torch.nonzero(train.data["step"] == 0).flatten()  # one row per episode: its room
        return frozenset(_layout_key(layouts[int(i)].numpy()) for i in firsts)
    return _regenerated_train_keys(config.data_seed, config.train_seeds, config.size, config.max_walls,
                                   config.max_obstacles)


def _generator_config(config: MiniGridGoalConfig) -> MiniSSMBConfig:
    if not config.data:
        return MiniSSMBConfig(seed=config.data_seed, max_walls=config.max_walls, max_obstacles=config.max_obstacles,
                              size=config.size)
    meta = MiniSSMB(config.data, "test", verify=False).metadata["generator"]
    return MiniSSMBConfig(seed=int(meta["seed"]), max_walls=int(meta["max_walls"]),
                          max_obstacles=int(meta["max_obstacles"]), size=int(meta["size"]))


class MiniGridGoalTask:
    """The episodes of a :class:`MiniGridGoalConfig` (see the module docstring).

    Args:
        config: the task's options.
    """

    def __init__(self, config: MiniGridGoalConfig | None = None):
        self.config = config = config or MiniGridGoalConfig()
        if config.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {config.episodes}")
        if not 1 <= config.min_distance <= config.max_distance:
            raise ValueError(f"need 1 <= min_distance <= max_distance, got {config.min_distance}, {config.max_distance}")
        if config.split not in ("test", "val"):
            raise ValueError(f"split must be 'test' or 'val' (held-out rooms), got {config.split!r}")
        if config.step_limit < 0 or config.limit_factor <= 0:
            raise ValueError(f"step_limit must be >= 0 and limit_factor > 0, got {config.step_limit}, {config.limit_factor}")
        if config.data and not (Path(config.data) / "metadata.json").is_file():
            raise FileNotFoundError(f"data={config.data}: no Mini-SSMB there ({Path(config.data) / 'metadata.json'} not found)")
        self.generator = _generator_config(config)
        self.train_keys = train_layout_keys(config)
        self._rooms = CoCoMiniGridEnv(size=self.generator.size, max_walls=self.generator.max_walls,
                                      max_obstacles=self.generator.max_obstacles)
        self._episodes: dict[int, GoalEpisode] = {}

    def __len__(self) -> int:
        return self.config.episodes

    def __iter__(self):
        return (self.episode(i) for i in range(len(self)))

    def episode(self, i: int) -> GoalEpisode:
        """Episode ``i`` (deterministic in ``(seed, i)``)."""
        if i not in self._episodes:
            self._episodes[i] = self._make(i)
        return self._episodes[i]

    def _make(self, i: int) -> GoalEpisode:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, i])
        for _ in range(10_000):
            # a held-out room: never a training seed, and never a training layout
            layout_seed = self.generator.episode_seed(cfg.split, int(rng.integers(0, 10**6)))
            self._rooms.reset(seed=layout_seed)
            start = self._rooms.get_state()
            if _layout_key(start.layout) in self.train_keys:
                continue
            goal = self._goal(start, rng)
            if goal is None:  # a room too small for the distance range: draw another
                continue
            pose, d = goal
            state = MiniGridState(start.layout, (pose[0], pose[1]), pose[2])
            limit = cfg.step_limit or math.ceil(cfg.limit_factor * d)
            path = shortest_path(start.layout, _pose(start), pose, avoid=(GOAL,))
            return GoalEpisode(i, layout_seed, start, state, d, limit, path)
        raise RuntimeError(f"no room with a goal {cfg.min_distance}..{cfg.max_distance} moves away in 10000 draws")

    def _goal(self, start: MiniGridState, rng: np.random.Generator) -> tuple[Pose, int] | None:
        cfg = self.config
        full = pose_distances(start.layout, _pose(start))
        around = pose_distances(start.layout, _pose(start), avoid=(GOAL,))
        by_distance: dict[int, list[Pose]] = {}
        for pose, d in sorted(around.items()):  # sorted: the same order on every platform
            if cfg.min_distance <= d <= cfg.max_distance and full[pose] == d:
                by_distance.setdefault(d, []).append(pose)
        if not by_distance:
            return None
        distances = sorted(by_distance)
        d = distances[int(rng.integers(len(distances)))]
        poses = by_distance[d]
        return poses[int(rng.integers(len(poses)))], d

    @staticmethod
    def reached(state: MiniGridState, episode: GoalEpisode) -> bool:
        """Success: the agent's pose (position and direction) equals the goal pose."""
        return _pose(state) == _pose(episode.goal)

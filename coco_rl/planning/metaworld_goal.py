"""MetaWorld goal reaching from a goal image, as in VP²: the goal is the final frame of
MetaWorld's scripted expert from the episode's seeded reset, and the episode succeeds
when MetaWorld's ``success`` flag is set at any step.

Episode ``i`` uses the seed of test episode ``i`` of the MetaWorld collection
(:func:`coco_rl.data.metaworld.episode_seed` with split ``"test"``: odd, never a
training seed), so its start configuration (object and goal positions) is one the models
never trained on; ``split="val"`` takes val episode ``i``'s seed instead, for choosing
planner settings without scoring the test resets. The task's index in that collection is its place in
:data:`~coco_rl.data.metaworld.PAPER_TASKS`; other tasks use block ``OTHER_TASK_INDEX``,
which no collection of the paper's tasks uses. The expert runs without noise for
``expert_steps`` steps; its last frame is the goal, stored with the seed (VP²'s goal
file holds the same pair).

Needs the ``metaworld`` extra and an OpenGL backend (``MUJOCO_GL=egl``).

Examples:
    >>> import pytest; _ = pytest.importorskip("metaworld")
    >>> from coco_rl.planning.metaworld_goal import MetaWorldGoalConfig, MetaWorldGoalTask
    >>> task = MetaWorldGoalTask(MetaWorldGoalConfig(task="reach", episodes=1, expert_steps=3, max_steps=2))
    >>> ep = task.episode(0)
    >>> ep.seed % 2, tuple(ep.goal_image.shape), ep.goal_image.dtype
    (1, (3, 64, 64), torch.uint8)
    >>> task.close()
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from ..data.metaworld import PAPER_TASKS, episode_seed

__all__ = ["MetaWorldGoalConfig", "MetaWorldGoalEpisode", "MetaWorldGoalTask", "OTHER_TASK_INDEX"]

OTHER_TASK_INDEX = 999
"""The seed block of tasks outside ``PAPER_TASKS`` (the collection's last task block)."""


@dataclass
class MetaWorldGoalConfig:
    """Options of :class:`MetaWorldGoalTask`."""

    task: str = "button-press-topdown-wall"
    """MetaWorld v3 task name."""
    episodes: int = 5
    seed: int = 0
    """Base seed of the MetaWorld collection the models trained on (``collect_metaworld(seed=)``)."""
    task_index: int = -1
    """The task's index in that collection (-1: its place in ``PAPER_TASKS``, else ``OTHER_TASK_INDEX``)."""
    max_steps: int = 50
    """Real steps allowed per episode."""
    expert_steps: int = 100
    """Steps of the scripted expert whose final frame is the goal (the collection's episode length)."""
    image_size: int = 64
    camera: str = "corner"
    split: str = "test"
    """The collection split whose seeds give the resets: ``test`` (reported figures) or ``val`` (choosing settings)."""


@dataclass
class MetaWorldGoalEpisode:
    """One MetaWorld goal-image episode: the reset seed and the expert's final frame."""

    index: int
    seed: int
    goal_image: torch.Tensor
    """uint8 ``[3, H, W]``."""
    expert_success: bool
    """Whether the expert succeeded on the way to the goal frame."""
    step_limit: int
    expert_first_success: int = -1
    """The step after which the expert first succeeded (1-based; -1: never): a planner allowed
    fewer steps than this cannot do what the expert did."""

    def to_json(self) -> dict:
        return {"index": self.index, "seed": self.seed, "expert_success": self.expert_success,
                "expert_first_success": self.expert_first_success, "step_limit": self.step_limit}


class MetaWorldGoalTask:
    """Episodes of a MetaWorld task with goal images from the scripted expert.

    Args:
        config: the task's options.
        device: where the env's tensors live.
    """

    def __init__(self, config: MetaWorldGoalConfig | None = None, *, device=None):
        from ..envs.metaworld import MetaWorldExpertPolicy, MetaWorldPixelEnv

        self.config = cfg = config or MetaWorldGoalConfig()
        if cfg.split not in ("test", "val"):
            raise ValueError(f"split must be 'test' or 'val' (held-out resets), got {cfg.split!r}")
        if cfg.episodes < 1 or cfg.max_steps < 1 or cfg.expert_steps < 1:
            raise ValueError(f"episodes, max_steps and expert_steps must be >= 1, got {cfg.episodes}, "
                             f"{cfg.max_steps}, {cfg.expert_steps}")
        # one env for the expert's goal run and the episode: max_steps high enough for both
        self.env = MetaWorldPixelEnv(cfg.task, image_size=cfg.image_size, camera=cfg.camera,
                                     max_steps=max(cfg.max_steps, cfg.expert_steps), device=device)
        self.expert = MetaWorldExpertPolicy(self.env.task, noise=0.0)
        if cfg.task_index >= 0:
            self.task_index = cfg.task_index
        else:
            self.task_index = PAPER_TASKS.index(self.env.task) if self.env.task in PAPER_TASKS else OTHER_TASK_INDEX
        self._episodes: dict[int, MetaWorldGoalEpisode] = {}

    def __len__(self) -> int:
        return self.config.episodes

    def __iter__(self):
        return (self.episode(i) for i in range(len(self)))

    def episode(self, i: int) -> MetaWorldGoalEpisode:
        """Episode ``i``: its seed and the expert's final frame from that seed's reset."""
        if i not in self._episodes:
            seed = episode_seed(self.config.seed, self.task_index, self.config.split, i)
            self.env.set_seed(seed)
            td = self.env.rollout(self.config.expert_steps, self.expert, auto_reset=True, break_when_any_done=False)
            goal = td.get(("next", "pixels"))[-1].cpu().clone()
            success = td.get(("next", "success")).reshape(-1)  # (expert_steps,)
            ever = bool(success.any())
            first = int(success.nonzero()[0, 0]) + 1 if ever else -1
            self._episodes[i] = MetaWorldGoalEpisode(i, seed, goal, ever, self.config.max_steps, first)
        return self._episodes[i]

    def start(self, episode: MetaWorldGoalEpisode) -> TensorDictBase:
        """The real env reset to the episode's start (the same seeded reset as the expert's)."""
        self.env.set_seed(episode.seed)
        return self.env.reset()

    @staticmethod
    def reached(td: TensorDictBase) -> bool:
        """MetaWorld's ``success`` flag after the latest step."""
        return bool(td.get("success").any())

    def close(self) -> None:
        self.env.close()

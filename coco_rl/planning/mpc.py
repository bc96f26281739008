"""Closed-loop goal-image MPC: the episode loop of ``recipes/plan_worldmodel.py`` and
``benchmarks/planning.py``.

At every step an agent picks an action from the real observation: a
:class:`PlannerAgent` builds the planner's start state from it (a world model: its
``context_frames`` latest real frames through ``env.context``; the true simulator: the
real state itself) and returns the first action of the planner's plan; a
:class:`RandomAgent` draws one uniformly. :func:`run_episode` executes the action
(``action_repeat`` times) in the real env and stops at success or the step limit.

Examples:
    >>> import torch
    >>> from coco_rl.envs import MiniGridStateEnv
    >>> from coco_rl.planning import ExhaustivePlanner
    >>> from coco_rl.planning.minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask
    >>> from coco_rl.planning.mpc import PlannerAgent, run_episode, simulator_start
    >>> task = MiniGridGoalTask(MiniGridGoalConfig(episodes=1, min_distance=3, max_distance=3, train_seeds=50))
    >>> ep = task.episode(0)
    >>> sim = MiniGridStateEnv()
    >>> agent = PlannerAgent(ExhaustivePlanner(sim, horizon=3), simulator_start(sim))
    >>> reached = lambda td: task.reached(sim.states(td)[0], ep)
    >>> result = run_episode(sim, sim.start(ep.start), agent, ep.goal_image, reached, ep.step_limit)
    >>> result.success, result.steps, result.frames.shape[0], result.plan_frames.shape[0]
    (True, 3, 4, 3)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, OneHot
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

__all__ = ["PlannerAgent", "RandomAgent", "EpisodeResult", "run_episode", "imagine", "world_model_start",
           "simulator_start"]

StartFn = Callable[[list[torch.Tensor], TensorDictBase], TensorDictBase]


def world_model_start(env, context_frames: int) -> StartFn:
    """Start states of a :class:`~coco_rl.envs.CoCoWorldModelEnv` from the real frames so
    far: the ``context_frames`` latest, the first one repeated while fewer exist (as
    Mini-SSMB's ``context_indices`` does)."""
    if context_frames < 1:
        raise ValueError(f"context_frames must be >= 1, got {context_frames}")

    def start(frames: list[torch.Tensor], state: TensorDictBase) -> TensorDictBase:
        ctx = frames[-context_frames:]
        ctx = [ctx[0]] * (context_frames - len(ctx)) + list(ctx)
        return env.context(torch.stack(ctx).to(env.device))

    return start


def simulator_start(env) -> StartFn:
    """Start states of a :class:`~coco_rl.envs.MiniGridStateEnv` (the true simulator): the
    real state itself."""

    def start(frames: list[torch.Tensor], state: TensorDictBase) -> TensorDictBase:
        return env.start(env.states(state)[0])

    return start


@torch.no_grad()
def imagine(env: EnvBase, start: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
    """The frames ``[H, 3, H, W]`` the model env predicts for ``actions`` ``[H, *action]``
    from ``start`` (batch ``()``)."""
    frames, state = [], start.exclude("next")
    for t in range(actions.shape[0]):
        state.set("action", actions[t].to(env.device))
        out = env.step(state)
        frames.append(out.get(("next", "pixels")))
        state = step_mdp(out, exclude_action=True)
    return torch.stack(frames)


class PlannerAgent:
    """Replans from the real observation at every step with a goal-image planner.

    Args:
        planner: a planner of :mod:`coco_rl.planning` over a model env.
        start: builds the planner's start state from the real frames so far and the real
            env's TensorDict (:func:`world_model_start`, :func:`simulator_start`).
    """

    def __init__(self, planner, start: StartFn):
        self.planner = planner
        self.start = start

    def begin(self, goal: torch.Tensor) -> None:
        """A new episode towards the goal image ``[3, H, W]``."""
        self.planner.reset()
        self.planner.set_goal(goal)

    def act(self, frames: list[torch.Tensor], state: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        """The action and the start state it was planned from."""
        start = self.start(frames, state)
        return self.planner(start.clone()).get("action"), start

    def imagined(self, start: TensorDictBase) -> torch.Tensor | None:
        """The frames the model predicts for the latest plan from ``start``."""
        best = self.planner.best_actions
        return None if best is None else imagine(self.planner.env, start, best)


class RandomAgent:
    """Uniformly random actions of an action spec (one-hot, or within the bounds).

    Args:
        action_spec: a ``OneHot`` or ``Bounded`` spec.
        seed: seed of the agent's generator.
    """

    def __init__(self, action_spec, seed: int = 0):
        if not isinstance(action_spec, (OneHot, Bounded)):
            raise TypeError(f"RandomAgent draws from OneHot or Bounded specs, got {type(action_spec).__name__}")
        self.spec = action_spec
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def begin(self, goal: torch.Tensor) -> None:
        pass

    def act(self, frames, state) -> tuple[torch.Tensor, None]:
        spec = self.spec
        if isinstance(spec, OneHot):
            idx = torch.randint(spec.space.n, (), generator=self.generator)
            action = torch.nn.functional.one_hot(idx, spec.space.n).to(spec.dtype)
        else:
            low, high = spec.space.low.cpu(), spec.space.high.cpu()
            action = (low + (high - low) * torch.rand(low.shape, generator=self.generator)).to(spec.dtype)
        return action.to(spec.device), None

    def imagined(self, start) -> None:
        return None


@dataclass
class EpisodeResult:
    """What one closed-loop episode did."""

    success: bool
    steps: int
    """Real env steps taken (to the success, or the step limit)."""
    decision_seconds: list[float] = field(default_factory=list)
    """Wall-clock seconds of every decision (start state and planning)."""
    frames: torch.Tensor | None = None
    """The executed real frames ``[steps + 1, 3, H, W]`` (the start frame first)."""
    plan_frames: torch.Tensor | None = None
    """The frames the model imagined for the first decision's plan ``[H, 3, H, W]`` (``None``: no model)."""
    actions: list = field(default_factory=list)
    """Every decision's action: an index for one-hot actions, a list of floats otherwise."""
    ended: bool = False
    """The real env ended the episode (``done``) before the goal was reached."""


def run_episode(
    env: EnvBase,
    start: TensorDictBase,
    agent,
    goal: torch.Tensor,
    reached: Callable[[TensorDictBase], bool],
    step_limit: int,
    action_repeat: int = 1,
) -> EpisodeResult:
    """Closed-loop MPC in the real ``env`` from its state ``start`` (batch ``()``) until
    ``reached(td)`` is true, the env reports ``done`` (a failure, unless that step reached the
    goal) or ``step_limit`` real steps were taken; each decision's action is executed
    ``action_repeat`` times (one decision per ``action_repeat`` steps)."""
    if step_limit < 1 or action_repeat < 1:
        raise ValueError(f"step_limit and action_repeat must be >= 1, got {step_limit}, {action_repeat}")
    agent.begin(goal)
    td = start
    frames = [td.get("pixels").cpu()]
    seconds: list[float] = []
    actions: list = []
    plan_frames = None
    steps, success, ended = 0, False, False
    while steps < step_limit and not success and not ended:
        t0 = time.perf_counter()
        action, planned_from = agent.act(frames, td)
        seconds.append(time.perf_counter() - t0)
        flat = action.detach().cpu()
        actions.append(int(flat.argmax()) if not flat.is_floating_point() else flat.tolist())
        if plan_frames is None and planned_from is not None:  # the first plan, imagined (not timed)
            plan_frames = agent.imagined(planned_from)
            plan_frames = None if plan_frames is None else plan_frames.cpu()
        for _ in range(action_repeat):
            td = step_mdp(env.step(td.set("action", action.to(env.device))), exclude_action=True)
            frames.append(td.get("pixels").cpu())
            steps += 1
            success = bool(reached(td))
            ended = not success and bool(td.get("done", torch.zeros(1, dtype=torch.bool)).any())
            if success or ended or steps >= step_limit:
                break
    return EpisodeResult(success, steps, seconds, torch.stack(frames), plan_frames, actions, ended)


"""Goal-image MPC planners on TorchRL's :class:`~torchrl.modules.planners.MPCPlannerBase`.

Every planner scores candidate action sequences by rolling the env out from the current
state and summing :class:`~coco_rl.planning.GoalImageCost` over the predicted frames; it
returns the first action of its plan (closed-loop MPC: call it at every step).

* :class:`CEMGoalPlanner`: continuous actions, cross-entropy method with time-correlated
  Gaussian noise, samples clipped to the action bounds.
* :class:`MPPIGoalPlanner`: continuous actions, MPPI (exponentially weighted average),
  fixed std, warm start from the previous plan.
* :class:`CategoricalCEMPlanner`: one-hot (or index) actions, CEM over per-step
  categorical distributions.
* :class:`ExhaustivePlanner`: every one of the ``A ** H`` discrete sequences (the reference
  for short horizons).

Candidates share one context: the start TensorDict ``[*batch]`` is expanded to
``[*batch, S]`` without copying (stride-0 views, ``unsqueeze(-1).expand``), each step sets
the candidates' actions, calls ``env.step`` and ``step_mdp``; only the running cost
``[*batch, S]`` is kept, not the rollout's frames. The env must have ``batch_size=()``
and accept TensorDicts of any leading batch shape (``CoCoWorldModelEnv`` does). By default
the whole horizon is scored even past a ``done`` flag (VP²'s cost covers every predicted
frame); ``on_done="fail"`` reads ``done`` as "the episode ended before the goal": from the
step that reports it on, a candidate pays :meth:`GoalImageCost.max_frame_cost` per step, more
than any frame can cost, so every plan that stays in its episode ranks first. A world model
env's ``done`` is its termination head's; use it where the goal is not a terminal state.

The goal image is the planner's (``goal=`` / :meth:`set_goal`), or per call the
TensorDict's ``goal_key`` entry (``[*batch, 3, H, W]``), which wins when present.

Examples:
    >>> import torch
    >>> from coco_rl.envs import CoCoWorldModelEnv
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> from coco_rl.planning import CategoricalCEMPlanner
    >>> _ = torch.manual_seed(0)
    >>> env = CoCoWorldModelEnv(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=3)))
    >>> start = env.context(torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8))
    >>> goal = torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8)
    >>> planner = CategoricalCEMPlanner(env, goal=goal, horizon=2, samples=8, elites=2, iterations=1)
    >>> action = planner(start)["action"]
    >>> action.shape, int(action.sum())
    (torch.Size([4]), 1)
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp
from torchrl.modules.planners import MPCPlannerBase

from .cost import GoalImageCost

__all__ = [
    "CEMConfig",
    "MPPIConfig",
    "CategoricalCEMConfig",
    "ExhaustiveConfig",
    "CEMGoalPlanner",
    "MPPIGoalPlanner",
    "CategoricalCEMPlanner",
    "ExhaustivePlanner",
    "correlated_noise",
    "shift_plan",
]


# ---------------------------------------------------------------------------- configs
@dataclass
class CEMConfig:
    """Options of :class:`CEMGoalPlanner` (defaults: VP²'s CEM; ``horizon``, ``init_std`` ours)."""

    horizon: int = 5
    """Planning horizon H (steps rolled out per candidate)."""
    samples: int = 200
    """Candidate sequences per iteration."""
    iterations: int = 3
    """CEM refits per call."""
    elites: int = 10
    """Lowest-cost candidates the mean and std are refitted to (5% of 200)."""
    beta: float = 0.5
    """Noise correlation over time, see :func:`correlated_noise` (0: independent steps)."""
    init_std: float = 0.5
    """Initial std of every action dim, in action units (capped at half the bounds' range)."""
    execute: Literal["best", "mean"] = "best"
    """Execute the best sample of the last iteration (``"best"``) or the elite mean."""
    warm_start: bool = False
    """Start from the previous call's plan shifted by one step (:func:`shift_plan`)."""
    seed: int | None = None
    """Seed of the planner's own generator (``None``: torch's global generator)."""


@dataclass
class MPPIConfig:
    """Options of :class:`MPPIGoalPlanner` (defaults: VP²'s MPPI; ``horizon``, ``std``, ``beta`` ours)."""

    horizon: int = 5
    """Planning horizon H (steps rolled out per candidate)."""
    samples: int = 200
    """Candidate sequences per iteration."""
    iterations: int = 1
    """Weighted-average updates per call."""
    gamma: float = 0.05
    """Inverse temperature: weights ``exp(gamma * (score - max score))``, score = -cost."""
    std: float = 0.5
    """Fixed sampling std of every action dim, in action units."""
    beta: float = 0.0
    """Noise correlation over time, see :func:`correlated_noise` (0: independent steps)."""
    warm_start: bool = True
    """Start from the previous call's plan shifted by one step (:func:`shift_plan`)."""
    seed: int | None = None
    """Seed of the planner's own generator (``None``: torch's global generator)."""


@dataclass
class CategoricalCEMConfig:
    """Options of :class:`CategoricalCEMPlanner` (``smoothing`` and ``horizon`` ours)."""

    horizon: int = 5
    """Planning horizon H (steps rolled out per candidate)."""
    samples: int = 200
    """Candidate sequences per iteration."""
    iterations: int = 3
    """Refits of the per-step categorical distributions per call."""
    elites: int = 10
    """Lowest-cost candidates the probabilities are refitted to."""
    smoothing: float = 0.1
    """Refit ``p <- smoothing * p + (1 - smoothing) * elite frequencies``."""
    execute: Literal["best", "mode"] = "best"
    """Execute the best sample of the last iteration or the most likely first action."""
    warm_start: bool = False
    """Start from the previous call's probabilities shifted by one step (last repeated)."""
    seed: int | None = None
    """Seed of the planner's own generator (``None``: torch's global generator)."""
    tie_tolerance: float = 0.0
    """``execute="best"``: a uniformly random sample among those whose cost is at most
    ``(1 + tie_tolerance) x`` the best (0: the best itself). A model's rendering errors
    otherwise decide between plans its cost cannot tell apart, the same way every step."""


@dataclass
class ExhaustiveConfig:
    """Options of :class:`ExhaustivePlanner`."""

    horizon: int = 3
    """Planning horizon H (``A ** H`` sequences are scored)."""
    max_batch: int | None = None
    """Score at most this many sequences per rollout (``None``: all at once)."""


# ---------------------------------------------------------------------------- helpers
def correlated_noise(
    shape: tuple[int, ...], beta: float, time_dim: int, *, generator: torch.Generator | None = None,
    device=None, dtype=torch.float32,
) -> torch.Tensor:
    """Standard-normal noise correlated over ``time_dim`` (an AR(1) process).

    ``noise_0 = eps_0`` and ``noise_t = beta * noise_{t-1} + sqrt(1 - beta**2) * eps_t`` with
    ``eps_t ~ N(0, 1)`` i.i.d.: every ``noise_t`` is ``N(0, 1)`` and
    ``corr(noise_t, noise_{t+k}) = beta ** k``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> n = correlated_noise((20000, 2), 0.5, time_dim=1, generator=g)
        >>> round(float(torch.corrcoef(n.T)[0, 1]), 1), round(float(n[:, 1].std()), 1)
        (0.5, 1.0)
    """
    if not 0.0 <= beta < 1.0:
        raise ValueError(f"beta must be in [0, 1), got {beta}")
    eps = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    if beta == 0.0:
        return eps
    eps = eps.movedim(time_dim, 0)
    out = torch.empty_like(eps)
    out[0] = eps[0]
    scale = (1.0 - beta**2) ** 0.5
    for t in range(1, eps.shape[0]):
        out[t] = beta * out[t - 1] + scale * eps[t]
    return out.movedim(0, time_dim)


def shift_plan(plan: torch.Tensor, time_dim: int) -> torch.Tensor:
    """The plan one step later: drop the first step, repeat the last one.

    Examples:
        >>> shift_plan(torch.tensor([[1.0], [2.0], [3.0]]), time_dim=0).flatten().tolist()
        [2.0, 3.0, 3.0]
    """
    last = plan.narrow(time_dim, plan.shape[time_dim] - 1, 1)
    return torch.cat([plan.narrow(time_dim, 1, plan.shape[time_dim] - 1), last], dim=time_dim)


def _options(config_cls, config, options):
    config = config_cls() if config is None else config
    if not isinstance(config, config_cls):
        raise TypeError(f"config must be a {config_cls.__name__}, got {type(config).__name__}")
    unknown = set(options) - {f.name for f in dataclasses.fields(config_cls)}
    if unknown:
        raise TypeError(f"unknown {config_cls.__name__} option(s) {sorted(unknown)}")
    config = dataclasses.replace(config, **options)
    if config.horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {config.horizon}")
    samples, elites = getattr(config, "samples", None), getattr(config, "elites", None)
    if samples is not None and samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    if elites is not None and not 1 <= elites <= samples:
        raise ValueError(f"elites must be in [1, samples={samples}], got {elites}")
    return config


# ------------------------------------------------------------------------------- base
class _GoalPlanner(MPCPlannerBase):
    """Rollouts of candidate action sequences scored by the goal-image cost."""

    config_class: type
    """The planner's options dataclass (``config`` and keyword ``options`` build it)."""

    def __init__(
        self,
        env: EnvBase,
        config=None,
        *,
        goal: torch.Tensor | None = None,
        cost: GoalImageCost | None = None,
        pixels_key: NestedKey = "pixels",
        goal_key: NestedKey = "goal_pixels",
        action_key: NestedKey = "action",
        on_done: Literal["ignore", "fail"] = "ignore",
        **options,
    ):
        if on_done not in ("ignore", "fail"):
            raise ValueError(f"on_done must be 'ignore' (score every frame) or 'fail' (an ended episode "
                             f"missed the goal), got {on_done!r}")
        if tuple(env.batch_size) != ():
            raise ValueError(
                f"the planners need an env with batch_size=() that accepts any leading batch shape, "
                f"got batch_size={tuple(env.batch_size)}"
            )
        super().__init__(env, action_key=action_key)
        self.cost = cost if cost is not None else GoalImageCost()
        if goal is not None:
            self.cost.set_goal(goal)
        self.pixels_key = pixels_key
        self.goal_key = goal_key
        self.action_key = action_key
        self.on_done = on_done
        self.plan: torch.Tensor | None = None
        """The latest call's plan (warm start source), ``[*batch, H, *action]``."""
        self.init_plan: torch.Tensor | None = None
        """The plan the latest call started from."""
        self.best_actions: torch.Tensor | None = None
        """The action sequence whose first action the latest call returned, in the env's action
        form ``[*batch, H, *action]`` (to imagine or draw the plan)."""
        self.config = _options(self.config_class, config, options)
        self._check_spec()  # fail early on an action spec the planner cannot plan

    def _check_spec(self) -> None:
        raise NotImplementedError

    def set_goal(self, goal: torch.Tensor) -> None:
        """The goal image ``[3, H, W]`` (or ``[*batch, 3, H, W]``), uint8 or float in [0, 1]."""
        self.cost.set_goal(goal)

    def reset(self) -> None:
        """Forget the previous plan (call at the start of an episode)."""
        self.plan = None
        self.init_plan = None
        self.best_actions = None

    def _generator(self, seed: int | None) -> torch.Generator | None:
        if seed is None:
            return None
        if getattr(self, "_gen", None) is None:
            self._gen = torch.Generator(device=self.env.device or "cpu").manual_seed(seed)
        return self._gen

    def rollout_cost(self, tensordict: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Plan cost ``[*batch, S]`` of candidate actions ``[*batch, S, H, *action]`` from the
        state ``tensordict`` ``[*batch]``."""
        batch = tensordict.batch_size
        nb, na = len(batch), len(self.action_spec.shape)
        if tuple(actions.shape[:nb]) != tuple(batch) or actions.ndim != nb + 2 + na:
            raise ValueError(
                f"actions must be [*batch, S, H, *action] = [{', '.join(map(str, batch))}, S, H, "
                f"{', '.join(map(str, self.action_spec.shape))}], got {tuple(actions.shape)}"
            )
        s, h = actions.shape[nb], actions.shape[nb + 1]
        goal = tensordict.get(self.goal_key, None)
        goal = self.cost._goal(goal)
        if goal.ndim > 3:  # [*batch, 3, H, W]: one goal per row, shared by the row's candidates
            goal = goal.unsqueeze(-4)
        # the candidates share the start state: stride-0 views, no copy per candidate
        state = tensordict.exclude("next", self.goal_key).unsqueeze(nb).expand(*batch, s)
        total, ended = None, None
        for t in range(h):
            state.set(self.action_key, actions.select(nb + 1, t))
            out = self.env.step(state)
            frame = out.get(("next", self.pixels_key))
            c = self.cost.frame_cost(frame, goal)[..., 0]
            if self.on_done == "fail":
                done = out.get(("next", "done"))[..., 0]  # (*batch, S)
                ended = done if ended is None else ended | done
                c = torch.where(ended, c.new_tensor(self.cost.max_frame_cost(frame)), c)
            total = c if total is None else total + c
            if t + 1 < h:
                state = step_mdp(out, exclude_action=True)
        return total

    def _time_dim(self) -> int:
        return -1 - len(self.action_spec.shape)

    def _warm(self, fresh: torch.Tensor, warm_start: bool) -> torch.Tensor:
        if warm_start and self.plan is not None and self.plan.shape == fresh.shape:
            return shift_plan(self.plan, self._time_dim())
        return fresh


class _ContinuousPlanner(_GoalPlanner):
    def _check_spec(self) -> None:
        self._bounds()

    def _bounds(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        spec = self.action_spec
        if isinstance(spec, (OneHot, Categorical)) or not spec.dtype.is_floating_point:
            raise TypeError(f"{type(self).__name__} plans continuous actions; the env's action spec is "
                            f"{type(spec).__name__} (use CategoricalCEMPlanner or ExhaustivePlanner)")
        if isinstance(spec, Bounded):
            return spec.space.low, spec.space.high
        return None, None

    def _clip(self, actions: torch.Tensor) -> torch.Tensor:
        low, high = self._bounds()
        if low is None:
            return actions
        return torch.maximum(torch.minimum(actions, high.to(actions)), low.to(actions))

    def _start_mean(self, batch: torch.Size, horizon: int) -> torch.Tensor:
        low, high = self._bounds()
        shape = (*batch, horizon, *self.action_spec.shape)
        dev = self.env.device
        if low is None:
            return torch.zeros(shape, device=dev, dtype=self.action_spec.dtype)
        return ((low + high) / 2).to(device=dev, dtype=self.action_spec.dtype).expand(shape).clone()

    def _std(self, value: float, mean: torch.Tensor) -> torch.Tensor:
        low, high = self._bounds()
        std = torch.full_like(mean, value)
        if low is not None:  # never wider than half the range: most samples stay inside the bounds
            std = torch.minimum(std, ((high - low) / 2).to(std))
        return std


# -------------------------------------------------------------------------------- CEM
class CEMGoalPlanner(_ContinuousPlanner):
    """Cross-entropy method over continuous action sequences (VP²'s CEM).

    Each iteration samples ``samples`` sequences ``clip(mean + std * noise)`` with
    :func:`correlated_noise` (``beta``), clipped to the action spec's bounds, rolls them
    out, and refits ``mean`` and ``std`` to the ``elites`` lowest-cost ones. Executes the
    best sample of the last iteration (``execute="best"``) or the elite mean's first action.

    Args:
        env: a TorchRL env with ``batch_size=()`` emitting ``pixels``, continuous actions.
        config: a :class:`CEMConfig`; keyword ``options`` override its fields.
        goal, cost, pixels_key, goal_key, action_key: see the module docstring.

    Examples:
        >>> cfg = CEMConfig(samples=64, elites=8)
        >>> (cfg.samples, cfg.iterations, cfg.elites, cfg.beta, CEMConfig().samples)
        (64, 3, 8, 0.5, 200)
    """

    config_class = CEMConfig

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        cfg, batch = self.config, tensordict.batch_size
        nb = len(batch)  # the candidate dim of [*batch, S, H, *action]
        gen = self._generator(cfg.seed)
        mean = self._warm(self._start_mean(batch, cfg.horizon), cfg.warm_start)
        self.init_plan = mean.clone()
        std = self._std(cfg.init_std, mean)
        shape = (*batch, cfg.samples, cfg.horizon, *self.action_spec.shape)
        for _ in range(cfg.iterations):
            noise = correlated_noise(shape, cfg.beta, self._time_dim(), generator=gen,
                                     device=mean.device, dtype=mean.dtype)
            actions = self._clip(mean.unsqueeze(nb) + std.unsqueeze(nb) * noise)
            cost = self.rollout_cost(tensordict, actions)  # [*batch, S]
            idx = cost.topk(cfg.elites, dim=nb, largest=False).indices
            elites = _gather(actions, idx, nb)
            mean = elites.mean(dim=nb)
            std = elites.std(dim=nb, unbiased=False) if cfg.elites > 1 else torch.zeros_like(mean)
        best = _gather(actions, cost.argmin(dim=nb, keepdim=True), nb).squeeze(nb)
        self.plan = best if cfg.execute == "best" else mean
        self.best_actions = self.plan
        return self.plan.select(nb, 0)


# ------------------------------------------------------------------------------- MPPI
class MPPIGoalPlanner(_ContinuousPlanner):
    """MPPI over continuous action sequences (VP²'s MPPI).

    Samples ``clip(plan + std * noise)`` around the current plan with a fixed ``std``,
    weights each candidate by ``exp(gamma * (score - max score))`` (score = -cost,
    normalised to sum 1) and sets the plan to the weighted mean. The plan of one call,
    shifted by one step with its last action repeated (:func:`shift_plan`), starts the
    next call (``warm_start``; :meth:`reset` forgets it). Executes the plan's first action.

    Args:
        env: a TorchRL env with ``batch_size=()`` emitting ``pixels``, continuous actions.
        config: a :class:`MPPIConfig`; keyword ``options`` override its fields.
        goal, cost, pixels_key, goal_key, action_key: see the module docstring.

    Examples:
        >>> (MPPIConfig().samples, MPPIConfig().iterations, MPPIConfig().gamma, MPPIConfig().warm_start)
        (200, 1, 0.05, True)
    """

    config_class = MPPIConfig

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        cfg, batch = self.config, tensordict.batch_size
        nb = len(batch)
        gen = self._generator(cfg.seed)
        plan = self._warm(self._start_mean(batch, cfg.horizon), cfg.warm_start)
        self.init_plan = plan.clone()
        std = self._std(cfg.std, plan)
        shape = (*batch, cfg.samples, cfg.horizon, *self.action_spec.shape)
        for _ in range(cfg.iterations):
            noise = correlated_noise(shape, cfg.beta, self._time_dim(), generator=gen, device=plan.device, dtype=plan.dtype)
            actions = self._clip(plan.unsqueeze(nb) + std.unsqueeze(nb) * noise)
            score = -self.rollout_cost(tensordict, actions)  # [*batch, S]
            weights = torch.softmax(cfg.gamma * (score - score.amax(dim=nb, keepdim=True)), dim=nb)
            weights = weights.reshape(*weights.shape, *([1] * (actions.ndim - weights.ndim)))
            plan = (weights * actions).sum(dim=nb)
        self.plan = self.best_actions = plan
        return plan.select(nb, 0)


# ------------------------------------------------------------------ discrete planners
class _DiscretePlanner(_GoalPlanner):
    def _check_spec(self) -> None:
        self._n_actions()

    def _n_actions(self) -> int:
        spec = self.action_spec
        if isinstance(spec, OneHot):
            return spec.space.n
        if isinstance(spec, Categorical) and spec.shape == torch.Size([]):
            return spec.space.n
        raise TypeError(f"{type(self).__name__} plans one-hot (or scalar categorical) actions; the env's action spec "
                        f"is {type(spec).__name__} {tuple(spec.shape)} (use CEMGoalPlanner or MPPIGoalPlanner)")

    def _encode(self, idx: torch.Tensor) -> torch.Tensor:
        """Action indices ``[...]`` in the env's form (one-hot ``[..., A]`` or index)."""
        if isinstance(self.action_spec, OneHot):
            return torch.nn.functional.one_hot(idx, self._n_actions()).to(self.action_spec.dtype)
        return idx.to(self.action_spec.dtype)

    def _time_dim(self) -> int:
        return -2  # plans are probabilities [*batch, H, A] or indices [*batch, H] (see each planner)


class CategoricalCEMPlanner(_DiscretePlanner):
    """CEM over discrete action sequences with one categorical distribution per step.

    Each iteration samples ``samples`` index sequences from the per-step probabilities
    ``p`` ``[*batch, H, A]`` (uniform at first), rolls them out, and refits
    ``p <- smoothing * p + (1 - smoothing) * f`` where ``f`` is the frequency of every
    action at every step among the ``elites`` lowest-cost sequences. Executes the best
    sample of the last iteration (``execute="best"``) or the most likely first action.

    Args:
        env: a TorchRL env with ``batch_size=()`` emitting ``pixels``, one-hot actions.
        config: a :class:`CategoricalCEMConfig`; keyword ``options`` override its fields.
        goal, cost, pixels_key, goal_key, action_key: see the module docstring.
    """

    config_class = CategoricalCEMConfig

    def _check_spec(self) -> None:
        if not 0.0 <= self.config.smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {self.config.smoothing}")
        if not self.config.tie_tolerance >= 0.0:
            raise ValueError(f"tie_tolerance must be >= 0, got {self.config.tie_tolerance}")
        super()._check_spec()

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        cfg, batch = self.config, tensordict.batch_size
        nb, n = len(batch), self._n_actions()
        gen = self._generator(cfg.seed)
        fresh = torch.full((*batch, cfg.horizon, n), 1.0 / n, device=self.env.device)
        probs = self._warm(fresh, cfg.warm_start)
        self.init_plan = probs.clone()
        for _ in range(cfg.iterations):
            flat = probs.reshape(-1, n)  # [B*H, A] -> draws [B*H, S]
            idx = torch.multinomial(flat, cfg.samples, replacement=True, generator=gen)
            idx = idx.reshape(*batch, cfg.horizon, cfg.samples).movedim(-1, nb)  # [*batch, S, H]
            cost = self.rollout_cost(tensordict, self._encode(idx))
            top = cost.topk(cfg.elites, dim=nb, largest=False).indices
            elites = _gather(idx, top, nb)  # [*batch, elites, H]
            freq = torch.nn.functional.one_hot(elites, n).to(probs.dtype).mean(dim=nb)
            probs = cfg.smoothing * probs + (1.0 - cfg.smoothing) * freq
        self.plan = probs
        if cfg.execute == "best":
            seq = _gather(idx, self._pick_best(cost, nb, gen), nb).squeeze(nb)  # [*batch, H]
        else:
            seq = probs.argmax(-1)  # the most likely action of every step
        self.best_actions = self._encode(seq)
        return self._encode(seq[..., 0])

    def _pick_best(self, cost: torch.Tensor, dim: int, gen) -> torch.Tensor:
        """The index (kept ``dim``) of the executed sample: the lowest cost, or with
        ``tie_tolerance`` a uniform draw among the samples within it of the lowest."""
        tol = self.config.tie_tolerance
        if tol <= 0:
            return cost.argmin(dim=dim, keepdim=True)
        best = cost.amin(dim=dim, keepdim=True)
        near = cost <= best + tol * best.abs()
        draw = torch.rand(cost.shape, generator=gen, device=cost.device).masked_fill(~near, -1.0)
        return draw.argmax(dim=dim, keepdim=True)


class ExhaustivePlanner(_DiscretePlanner):
    """Scores all ``A ** H`` discrete action sequences; executes the best one's first action.

    Ties go to the first sequence in lexicographic order of the action indices. The
    scored sequences and costs of the latest call are kept in ``sequences`` ``[A**H, H]``
    and ``costs`` ``[*batch, A**H]``.

    Args:
        env: a TorchRL env with ``batch_size=()`` emitting ``pixels``, one-hot actions.
        config: an :class:`ExhaustiveConfig`; keyword ``options`` override its fields.
        goal, cost, pixels_key, goal_key, action_key: see the module docstring.
    """

    config_class = ExhaustiveConfig
    sequences: torch.Tensor | None = None
    """The sequences scored by the latest call, ``[A**H, H]``."""
    costs: torch.Tensor | None = None
    """Their costs, ``[*batch, A**H]``."""

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        cfg, batch = self.config, tensordict.batch_size
        nb, n = len(batch), self._n_actions()
        seqs = torch.tensor(list(itertools.product(range(n), repeat=cfg.horizon)), device=self.env.device)
        chunk = cfg.max_batch or len(seqs)
        costs = []
        for part in seqs.split(chunk):
            idx = part.expand(*batch, *part.shape)
            costs.append(self.rollout_cost(tensordict, self._encode(idx)))
        costs = torch.cat(costs, dim=nb)
        best = costs.argmin(dim=nb)  # first minimum: lexicographic tie-break
        self.sequences, self.costs = seqs, costs
        self.plan = seqs[best]
        self.best_actions = self._encode(self.plan)
        return self._encode(self.plan[..., 0])


def _gather(actions: torch.Tensor, idx: torch.Tensor, dim: int) -> torch.Tensor:
    """``actions[*batch, S, ...]`` at candidate indices ``idx`` ``[*batch, K]`` -> ``[*batch, K, ...]``."""
    idx = idx.reshape(*idx.shape, *([1] * (actions.ndim - idx.ndim))).expand(*idx.shape, *actions.shape[dim + 1:])
    return actions.gather(dim, idx)

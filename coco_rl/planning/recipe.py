"""``recipes/plan_worldmodel.py``: closed-loop goal-image MPC with a world model, the true
simulator or a random policy, on MiniGrid goal reaching or a MetaWorld task.

At every step the planner plans from the real observation (a world model's context is
its ``context_frames`` latest real frames, through ``env.context``), the first action is
executed (``action_repeat`` times), until success or the step limit. Writes under
``out``: ``results.json`` (per-episode success, steps, the action and planning seconds
of every decision, the config), ``goals.npz`` (each episode's seed and goal frame, VP²'s goal-file
pair), and ``strips/episode_NNN.png`` (the goal, the executed frames and the first plan's
imagined frames).

Examples:
    >>> from coco_rl.planning.recipe import parse_plan_args
    >>> cfg = parse_plan_args(["preset=debug", "checkpoint=simulator", "planner=exhaustive", "horizon=2"])
    >>> cfg.checkpoint, cfg.planner, cfg.horizon, cfg.episodes
    ('simulator', 'exhaustive', 2, 2)
    >>> parse_plan_args(["horizon=0"])
    Traceback (most recent call last):
    ...
    ValueError: horizon=0: the planning horizon must be >= 1
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..io import atomic_file, write_json
from ..loggers import check_logger, log_scalars, make_logger
from ..models.transformer import READOUTS
from ..cli import parse
from .cost import GoalImageCost
from .planners import CategoricalCEMPlanner, CEMGoalPlanner, ExhaustivePlanner, MPPIGoalPlanner

__all__ = ["PlanConfig", "PLAN_PRESETS", "RETIRED", "parse_plan_args", "run_planning", "format_summary", "summarise",
           "model_steps_per_decision", "save_strip", "build_agent", "check_config"]

PLANNERS = ("auto", "cem", "exhaustive", "mppi")
RETIRED = {"blur": 0.0, "moves_only": False, "remember_stays": False, "avoid_stays": False}
"""Options retired after their studies (docs/studies/), with the value they ran at when off: a
recorded cell holding that value is a run of the current config."""


@dataclass
class PlanConfig:
    """Options of ``recipes/plan_worldmodel.py`` (``key=value``; ``preset`` picks the defaults)."""

    preset: str = "cpu"
    """``cpu`` (the default: one decision <= 2 s on 2 CPU cores with the tiny model), ``debug`` (seconds), or VP²'s settings for a GPU: ``vp2`` (CEM), ``vp2_mppi`` (MPPI)."""
    checkpoint: str = "simulator"
    """A world-model checkpoint folder, ``simulator`` (the true MiniGrid dynamics: the upper bound) or ``random``."""
    task: str = "minigrid"
    """``minigrid`` (goal reaching on held-out rooms) or a MetaWorld task name (``button-press-topdown``, ...)."""
    planner: str = "auto"
    """``cem`` (categorical CEM on MiniGrid, VP²'s CEM on MetaWorld), ``exhaustive`` (MiniGrid), ``mppi`` (MetaWorld), ``auto`` (cem)."""
    samples: int = 64
    """Candidate sequences per iteration (CEM, MPPI)."""
    iterations: int = 2
    """Refits per decision (CEM, MPPI)."""
    elites: int = 8
    """Candidates the CEM refits to."""
    tie_tolerance: float = 0.0
    """Categorical CEM: execute a random sample among those within this relative cost of the best (0: the best)."""
    horizon: int = 4
    """Planning horizon (model steps per candidate)."""
    tile: int = 0
    """Count the tiles of this side (pixels) that differ from the goal instead of summing VP²'s error (0: VP²'s sum; MiniGrid's cell: 8)."""
    tile_threshold: float = 0.01
    """``tile > 0``: the mean squared difference (values in 0..1) above which a tile differs."""
    on_done: str = "ignore"
    """``ignore`` (VP²: score every imagined frame) or ``fail``: a plan whose env says its episode ended (a model's termination head; on MiniGrid also the real env and the simulator, which then end episodes on the GOAL tile as MiniGrid does) missed the goal."""
    action_repeat: int = 1
    """Real steps per planned action (for models trained on data collected with repeated actions)."""
    episodes: int = 20
    split: str = "test"
    """Held-out episodes from the ``test`` seeds (reported figures) or the ``val`` ones (choosing planner settings)."""
    seed: int = 0
    """MiniGrid: the episodes' seed; both tasks: the planner's and the random policy's seed."""
    min_distance: int = 3
    """MiniGrid: fewest moves to the goal pose."""
    max_distance: int = 8
    """MiniGrid: most moves to the goal pose."""
    step_limit: int = 0
    """MiniGrid: real steps per episode (0: twice the goal's distance)."""
    data: str = ""
    """MiniGrid: the Mini-SSMB folder the models trained on (its rooms are excluded exactly; empty: regenerated)."""
    data_seed: int = 0
    """Base seed of the training data (Mini-SSMB ``seed``; MetaWorld collection ``seed``)."""
    train_seeds: int = 6000
    """MiniGrid without ``data``: the training seeds whose rooms are excluded (Mini-SSMB small: 6000)."""
    max_steps: int = 100
    """MetaWorld: real steps per episode (the experts first succeed after 52-65 steps of the paper tasks: allow at least that)."""
    expert_steps: int = 100
    """MetaWorld: steps of the scripted expert whose final frame is the goal."""
    temperature: float = 0.0
    """World-model decoding: 0 greedy, > 0 sampled (seeded by ``seed``)."""
    readout: str = ""
    """World-model greedy readout: ``argmax``, ``mean`` (each FSQ digit's expectation, rounded) or empty (the checkpoint's)."""
    strips: int = -1
    """PNG strips of the first N episodes (-1: every episode, 0: none)."""
    threads: int = 0
    """Torch CPU threads (0: torch's default)."""
    out: str = "outputs/plan_worldmodel"
    device: str = "cpu"
    progress: bool = True
    logger: str = "csv"
    """Where the summary also goes: ``csv`` (``<out>/logs/``), ``tensorboard``, ``wandb`` or ``mlflow`` (TorchRL's loggers)."""

    @classmethod
    def debug(cls) -> "PlanConfig":
        """Seconds on a CPU: every code path with tiny budgets."""
        return cls(preset="debug", samples=16, iterations=1, elites=4, horizon=2, episodes=2, max_distance=4,
                   max_steps=3, expert_steps=5, out="outputs/plan_worldmodel_debug")

    @classmethod
    def cpu(cls) -> "PlanConfig":
        return cls()

    @classmethod
    def vp2(cls) -> "PlanConfig":
        """VP²'s CEM, sized for a GPU: 200 samples x horizon 10 x 3 iterations, 10 elites (5%), correlated
        noise (beta 0.5), the best sample of the last iteration executed, replanning every step. The
        model's window should hold the whole plan (``max_frames >= context_frames + 10``), or every
        imagined step past it recomputes the window."""
        return cls(preset="vp2", planner="cem", samples=200, iterations=3, elites=10, horizon=10,
                   out="outputs/plan_worldmodel_vp2")

    @classmethod
    def vp2_mppi(cls) -> "PlanConfig":
        """VP²'s default planner, MPPI, sized for a GPU: 200 samples x horizon 10 x 1 iteration, weights
        ``exp(0.05 (score - max))``, a fixed std, warm start from the previous plan shifted by one."""
        return cls(preset="vp2_mppi", planner="mppi", samples=200, iterations=1, horizon=10,
                   out="outputs/plan_worldmodel_vp2_mppi")


PLAN_PRESETS = {"debug": PlanConfig.debug, "cpu": PlanConfig.cpu, "vp2": PlanConfig.vp2, "vp2_mppi": PlanConfig.vp2_mppi}


def parse_plan_args(argv: Sequence[str]) -> PlanConfig:
    """``["key=value", ...]`` -> a checked :class:`PlanConfig` (``preset=`` first)."""
    cfg = parse(argv, PLAN_PRESETS, default="cpu")
    check_config(cfg)
    return cfg


def check_config(cfg: PlanConfig) -> None:
    """Raise ``ValueError`` naming the first bad option (``FileNotFoundError`` for a missing checkpoint)."""
    if cfg.horizon < 1:
        raise ValueError(f"horizon={cfg.horizon}: the planning horizon must be >= 1")
    check_logger(cfg.logger)
    for name in ("samples", "iterations", "elites", "action_repeat", "episodes"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name}={getattr(cfg, name)}: must be >= 1")
    if cfg.split not in ("test", "val"):
        raise ValueError(f"split={cfg.split!r}: 'test' (reported figures) or 'val' (choosing settings)")
    if cfg.on_done not in ("ignore", "fail"):
        raise ValueError(f"on_done={cfg.on_done!r}: 'ignore' (score every frame) or 'fail' (an ended episode missed the goal)")
    if cfg.tile < 0 or not 0.0 <= cfg.tile_threshold < 1.0:
        raise ValueError(f"tile={cfg.tile}, tile_threshold={cfg.tile_threshold}: tile >= 0 pixels (0: VP²'s summed "
                         "error), tile_threshold in [0, 1)")
    categorical_cem = cfg.task == "minigrid" and cfg.planner in ("auto", "cem")
    if cfg.tie_tolerance and not categorical_cem:
        raise ValueError(f"tie_tolerance={cfg.tie_tolerance}: only categorical CEM (task=minigrid, planner=cem) "
                         f"breaks ties; task={cfg.task} planner={cfg.planner} would ignore it")
    if cfg.readout not in ("", *READOUTS):
        raise ValueError(f"readout={cfg.readout!r}: argmax, mean, or empty for the checkpoint's own")
    if cfg.elites > cfg.samples:
        raise ValueError(f"elites={cfg.elites} exceeds samples={cfg.samples}")
    if cfg.planner not in PLANNERS:
        raise ValueError(f"planner={cfg.planner!r}: choose one of {', '.join(PLANNERS)}")
    if not cfg.task:
        raise ValueError("task= is empty: minigrid or a MetaWorld task name")
    minigrid = cfg.task == "minigrid"
    if not minigrid:
        _metaworld_task(cfg.task)
    if minigrid and cfg.planner == "mppi":
        raise ValueError("planner=mppi: MPPI plans continuous actions; MiniGrid's are discrete (cem or exhaustive)")
    if not minigrid and cfg.planner == "exhaustive":
        raise ValueError(f"planner=exhaustive: exhaustive search needs discrete actions; task={cfg.task} has "
                         "continuous ones (cem or mppi)")
    if not minigrid and cfg.checkpoint == "simulator":
        raise ValueError(f"checkpoint=simulator: the true-simulator planner exists for task=minigrid only "
                         f"(MetaWorld's MuJoCo state is not copied per candidate here), not task={cfg.task}")
    if cfg.checkpoint not in ("simulator", "random"):
        path = Path(cfg.checkpoint)
        if not path.is_dir():
            raise FileNotFoundError(f"checkpoint={cfg.checkpoint}: no such checkpoint folder (a folder written by "
                                    "recipes/train_worldmodel.py, or simulator / random)")


def _metaworld_task(name: str) -> str:
    from ..envs.metaworld import metaworld_task_names  # imports without metaworld; raises ImportError on use

    try:
        names = metaworld_task_names()
    except ImportError as err:
        raise ValueError(f"task={name!r}: not minigrid, and MetaWorld is not installed ({err})") from None
    short = name[: -len("-v3")] if name.endswith("-v3") else name
    if short not in names:
        raise ValueError(f"unknown task {name!r}: minigrid, or a MetaWorld task with a scripted expert "
                         f"({', '.join(names)})")
    return short


# --------------------------------------------------------------------------- agents
def _planner(cfg: PlanConfig, env, discrete: bool):
    kind = "cem" if cfg.planner == "auto" else cfg.planner
    cost = GoalImageCost(tile=cfg.tile, tile_threshold=cfg.tile_threshold)
    if discrete:
        if kind == "cem":
            return CategoricalCEMPlanner(env, cost=cost, horizon=cfg.horizon, samples=cfg.samples,
                                         iterations=cfg.iterations, elites=cfg.elites, seed=cfg.seed,
                                         tie_tolerance=cfg.tie_tolerance, on_done=cfg.on_done)
        if kind == "exhaustive":
            return ExhaustivePlanner(env, cost=cost, horizon=cfg.horizon, on_done=cfg.on_done)
        raise ValueError(f"planner={kind}: MPPI plans continuous actions; MiniGrid's are discrete (cem or exhaustive)")
    if kind == "cem":
        return CEMGoalPlanner(env, cost=cost, horizon=cfg.horizon, samples=cfg.samples, iterations=cfg.iterations,
                              elites=cfg.elites, seed=cfg.seed, on_done=cfg.on_done)
    if kind == "mppi":
        return MPPIGoalPlanner(env, cost=cost, horizon=cfg.horizon, samples=cfg.samples, iterations=cfg.iterations,
                               seed=cfg.seed, on_done=cfg.on_done)
    raise ValueError(f"planner={kind}: exhaustive search needs discrete actions; this task's are continuous (cem or mppi)")


def _budget(cfg: PlanConfig, planner) -> str:
    if isinstance(planner, ExhaustivePlanner):
        return f"all {planner._n_actions()}^{cfg.horizon} sequences"
    return f"{cfg.samples} samples x horizon {cfg.horizon} x {cfg.iterations} iteration(s)"


def build_agent(cfg: PlanConfig, minigrid: bool, real_action_spec):
    """The agent of ``cfg.checkpoint`` and a description of it (``dict``)."""
    from .mpc import PlannerAgent, RandomAgent, simulator_start, world_model_start

    if cfg.checkpoint == "random":
        return RandomAgent(real_action_spec, seed=cfg.seed), {"agent": "random", "label": "random policy"}
    if cfg.checkpoint == "simulator":
        from ..envs.minigrid_state import MiniGridStateEnv

        env = MiniGridStateEnv(terminate_on_goal=cfg.on_done == "fail", device=cfg.device)
        planner = _planner(cfg, env, discrete=True)
        kind = type(planner).__name__
        return PlannerAgent(planner, simulator_start(env)), {
            "agent": "simulator", "planner": kind, "budget": _budget(cfg, planner), "label": f"{kind} / true simulator"}
    from ..envs.world_model_env import CoCoWorldModelEnv

    env = CoCoWorldModelEnv(cfg.checkpoint, device=cfg.device, temperature=cfg.temperature)
    if cfg.temperature > 0:
        env.set_seed(cfg.seed)
    if cfg.readout:
        env.model.transformer.set_readout(cfg.readout)
    alg, mcfg = env.model.algebra, env.model.config
    if minigrid and (alg.kind != "discrete" or alg.n != 4):
        raise ValueError(f"checkpoint={cfg.checkpoint} takes {alg.kind} {mcfg.algebra!r} actions; task=minigrid needs a "
                         "model trained on Mini-SSMB (4 discrete actions)")
    if not minigrid and (alg.kind != "continuous" or alg.n != 4):
        raise ValueError(f"checkpoint={cfg.checkpoint} takes {alg.kind} {mcfg.algebra!r} actions ({alg.n}); "
                         f"task={cfg.task} needs a MetaWorld model (4-D continuous actions)")
    planner = _planner(cfg, env, discrete=minigrid)
    kind = type(planner).__name__
    return PlannerAgent(planner, world_model_start(env, mcfg.context_frames)), {
        "agent": "world_model", "planner": kind, "budget": _budget(cfg, planner), "checkpoint": str(cfg.checkpoint),
        "context_frames": mcfg.context_frames, "readout": env.model.transformer.config.readout,
        "label": f"{kind} / {cfg.checkpoint}"}


# ------------------------------------------------------------------------ outputs
_PAD = 128  # grey: padding cells of a strip (MiniGrid's floor is black)


def _columns(frames: torch.Tensor, limit: int) -> tuple[torch.Tensor, list[int]]:
    t = frames.shape[0]
    if t <= limit:
        return frames, list(range(t))
    keep = sorted({round(i * (t - 1) / (limit - 1)) for i in range(limit)})  # evenly, first and last included
    return frames[keep], keep


def save_strip(path: Path, goal: torch.Tensor, frames: torch.Tensor, plan: torch.Tensor | None, title: str,
               max_columns: int = 16) -> Path:
    """One episode's PNG: the goal, then the executed frames; below, the first plan's imagined frames."""
    from ..viz import save_frame_grid

    shown, steps = _columns(frames, max_columns)
    cols = 1 + max(len(shown), 0 if plan is None else 1 + len(plan))
    pad = torch.full((3, *goal.shape[-2:]), _PAD, dtype=torch.uint8)

    def row(items):
        items = list(items)
        return torch.stack(items + [pad] * (cols - len(items)))

    rows = [row([goal, *shown])]
    labels = ["real"]
    if plan is not None:
        rows.append(row([goal, frames[0], *plan]))
        labels.append("imagined")
    col_labels = ["goal"] + [f"t={s}" for s in steps] + [""] * (cols - 1 - len(steps))
    return save_frame_grid(torch.stack(rows), path, row_labels=labels, col_labels=col_labels, title=title)


def _save_goals(path: Path, seeds: list[int], goals: list[torch.Tensor]) -> None:
    with atomic_file(path) as tmp:
        np.savez(tmp, seeds=np.asarray(seeds, np.int64), goals=torch.stack(goals).numpy())


def goal_error(frame: torch.Tensor, goal: torch.Tensor) -> float:
    """Mean squared pixel error (in ``[0, 1]`` units) of a uint8 frame ``[3, H, W]`` to the goal image."""
    return float(((frame.float() - goal.float()) / 255).pow(2).mean())


def summarise(episodes: list[dict]) -> dict:
    """Success rate, steps, seconds per decision and the goal error left (final / start,
    averaged over episodes whose start differs from the goal) over per-episode records."""
    n = len(episodes)
    wins = [e for e in episodes if e["success"]]
    seconds = [s for e in episodes for s in e["decision_seconds"]]
    out = {
        "episodes": n, "successes": len(wins), "success_rate": len(wins) / n if n else float("nan"),
        "mean_steps_success": float(np.mean([e["steps"] for e in wins])) if wins else float("nan"),
        "decisions": len(seconds), "seconds_per_decision": float(np.mean(seconds)) if seconds else float("nan"),
        "max_seconds_per_decision": float(max(seconds)) if seconds else float("nan"),
    }
    ratios = [e["goal_error_final"] / e["goal_error_start"] for e in episodes
              if e.get("goal_error_start", 0.0) > 0.0]
    out["goal_error_ratio"] = float(np.mean(ratios)) if ratios else float("nan")
    firsts = [e["expert_first_success"] for e in episodes if e.get("expert_first_success", -1) > 0]
    if firsts:
        out["expert_first_success_mean"] = float(np.mean(firsts))
        # real steps the planner had against the expert's: what the expert did is out of reach past the limit
        out["episodes_limit_below_expert"] = sum(
            1 for e in episodes if 0 < e.get("step_limit", 0) < e.get("expert_first_success", -1))
    if episodes and "distance" in episodes[0]:
        by: dict[int, list[int]] = {}
        for e in episodes:
            by.setdefault(int(e["distance"]), []).append(int(e["success"]))
        out["success_by_distance"] = {str(d): [sum(v), len(v)] for d, v in sorted(by.items())}
    return out


def format_summary(result: dict) -> str:
    """The printed success table of a :func:`run_planning` result."""
    s, agent = result["summary"], result["agent"]
    head = f"{'agent':<44}{'episodes':>9}{'success':>9}{'steps (succ.)':>15}{'s/decision':>12}{'goal err left':>15}"
    label = agent["label"] if len(agent["label"]) <= 42 else "..." + agent["label"][-39:]
    line = (f"{label:<44}{s['episodes']:>9}{s['success_rate']:>9.3f}{s['mean_steps_success']:>15.2f}"
            f"{s['seconds_per_decision']:>12.4f}{s.get('goal_error_ratio', float('nan')):>15.3f}")
    lines = [result["description"], head, line]
    if s.get("episodes_limit_below_expert"):
        lines.append(f"note: in {s['episodes_limit_below_expert']} of {s['episodes']} episodes the expert first succeeded "
                     f"after more steps than allowed (expert mean {s['expert_first_success_mean']:.1f}): raise max_steps")
    if "success_by_distance" in s:
        lines.append("success by goal distance: " + ", ".join(f"{d} moves {w}/{n}" for d, (w, n) in s["success_by_distance"].items()))
    return "\n".join(lines)


# ---------------------------------------------------------------------------- run
def run_planning(cfg: PlanConfig) -> dict:
    """Run every episode; write ``results.json``, ``goals.npz`` and the strips; return the result."""
    from .mpc import run_episode

    check_config(cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    start_time = time.perf_counter()
    out = Path(cfg.out)
    minigrid = cfg.task == "minigrid"
    if minigrid:
        from ..envs.minigrid_state import MiniGridStateEnv
        from .minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask

        task = MiniGridGoalTask(MiniGridGoalConfig(
            episodes=cfg.episodes, seed=cfg.seed, min_distance=cfg.min_distance, max_distance=cfg.max_distance,
            step_limit=cfg.step_limit, data=cfg.data, data_seed=cfg.data_seed, train_seeds=cfg.train_seeds,
            split=cfg.split))
        # where plans treat an ended episode as failed, the real episodes end where MiniGrid's do
        real = MiniGridStateEnv(terminate_on_goal=cfg.on_done == "fail", device=cfg.device)
        real_spec = real.action_spec
        describe = (f"task minigrid: {cfg.episodes} held-out rooms (Mini-SSMB {cfg.split} seeds), goals "
                    f"{cfg.min_distance}-{cfg.max_distance} moves away, step limit "
                    f"{cfg.step_limit or '2x distance'}, seed {cfg.seed}")
    else:
        name = _metaworld_task(cfg.task)
        from .metaworld_goal import MetaWorldGoalConfig, MetaWorldGoalTask

        task = MetaWorldGoalTask(MetaWorldGoalConfig(task=name, episodes=cfg.episodes, seed=cfg.data_seed,
                                                     max_steps=cfg.max_steps, expert_steps=cfg.expert_steps,
                                                     split=cfg.split),
                                 device=cfg.device)
        real = task.env
        real_spec = real.action_spec
        describe = (f"task {name}: {cfg.episodes} {cfg.split}-seed resets, goal = the expert's frame after {cfg.expert_steps} "
                    f"steps, {cfg.max_steps} steps allowed, success at any step")
    try:
        agent, about = build_agent(cfg, minigrid, real_spec)
        if "budget" in about:
            describe += f"; planner {about['planner']} ({about['budget']})"
        records, seeds, goals = [], [], []
        bar = tqdm(range(cfg.episodes), desc="episodes", unit="ep", disable=not cfg.progress)
        for i in bar:
            ep = task.episode(i)
            if minigrid:
                start = real.start(ep.start)
                reached = (lambda td, ep=ep: task.reached(real.states(td)[0], ep))
            else:
                start, reached = task.start(ep), task.reached
            r = run_episode(real, start, agent, ep.goal_image, reached, ep.step_limit, cfg.action_repeat)
            rec = {**ep.to_json(), "success": r.success, "steps": r.steps, "ended": r.ended,
                   # a graded reading where success is rare: how much of the pixel gap to the goal is left
                   "goal_error_start": goal_error(r.frames[0], ep.goal_image),
                   "goal_error_final": goal_error(r.frames[-1], ep.goal_image),
                   "decision_seconds": r.decision_seconds, "actions": r.actions,
                   "mean_decision_seconds": float(np.mean(r.decision_seconds)) if r.decision_seconds else float("nan")}
            records.append(rec)
            seeds.append(ep.layout_seed if minigrid else ep.seed)
            goals.append(ep.goal_image)
            if cfg.strips < 0 or i < cfg.strips:
                verdict = f"success in {r.steps} steps" if r.success else f"failed ({r.steps} steps)"
                extra = f", goal {ep.distance} moves away" if minigrid else f", seed {ep.seed}"
                rec["strip"] = str(save_strip(out / "strips" / f"episode_{i:03d}.png", ep.goal_image, r.frames,
                                              r.plan_frames, f"episode {i}: {verdict}{extra}"))
            bar.set_postfix(success=f"{sum(e['success'] for e in records)}/{len(records)}")
        bar.close()
    finally:
        if not minigrid:
            task.close()
    _save_goals(out / "goals.npz", seeds, goals)
    result = {"config": asdict(cfg), "description": describe, "agent": about, "summary": summarise(records),
              "episodes": records, "seconds": time.perf_counter() - start_time}
    write_json(out / "results.json", result, default=float)
    log_scalars(make_logger(cfg.logger, out), "plan", result["summary"])
    return result



def model_steps_per_decision(cfg: PlanConfig, n_actions: int = 4) -> int:
    """Model steps one decision rolls out: candidates x horizon x iterations (exhaustive:
    ``n_actions ** horizon`` sequences x horizon).

    Examples:
        >>> model_steps_per_decision(PlanConfig(samples=64, horizon=4, iterations=2))
        512
    """
    if cfg.planner == "exhaustive":
        return n_actions**cfg.horizon * cfg.horizon
    return cfg.samples * cfg.horizon * cfg.iterations

"""Configuration of ``recipes/mbpo_metaworld.py``: the run's own fields plus the agent's
(``agent``: :class:`~coco_rl.rl.drqv2.DrQV2Config`) and MBPO's (``mbpo``:
:class:`~coco_rl.rl.mbpo.MBPOConfig`, itself holding the world model's
:class:`~coco_rl.models.WorldModelConfig` and its :class:`~coco_rl.objectives.LossConfig`), set by
dotted ``key=value`` options (:mod:`coco_rl.cli`): ``agent.hidden_dim=64``,
``mbpo.loss.kind=baseline``, ``mbpo.model.transformer.copy_logit=6``.

Frame counts are simulator frames, as DrQ-v2 and the peers count them (an agent step is
``action_repeat`` frames): ``total_frames``, ``eval_every``, ``seed_frames``,
``std_frames``, ``rollout_every``, ``transformer_every``, ``tokenizer_every``.

Examples:
    >>> from coco_rl.rl.config import parse_overrides
    >>> cfg = parse_overrides(["preset=debug", "algo=mbpo", "mbpo.loss.kind=baseline", "agent.hidden_dim=16", "seed=3"])
    >>> cfg.algo, cfg.mbpo.loss.kind, cfg.agent.hidden_dim, cfg.seed, cfg.episode_steps
    ('mbpo', 'baseline', 16, 3, 10)
    >>> parse_overrides(["algo=ppo"])
    Traceback (most recent call last):
    ...
    ValueError: algo='ppo': choose drqv2 or mbpo
    >>> parse_overrides(["hidden_dim=16"])
    Traceback (most recent call last):
    ...
    ValueError: unknown option 'hidden_dim' (did you mean 'agent.hidden_dim'?); options are: ...
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

from ..cli import parse
from ..loggers import check_logger
from .drqv2 import DrQV2Config
from .mbpo import DERIVED as MBPO_DERIVED
from .mbpo import MBPOConfig

__all__ = ["RLConfig", "parse_overrides", "PRESETS", "ALGOS", "BACKENDS", "DERIVED"]

ALGOS = ("drqv2", "mbpo")
BACKENDS = ("process", "ray")


@dataclass
class RLConfig:
    """Everything a DrQ-v2 or MBPO run on one MetaWorld task needs."""

    preset: str = "cpu"
    """``debug`` (seconds: smoke tests), ``cpu`` (2 CPU cores), ``paper`` (the peers' settings, a GPU job)."""
    task: str = "button-press-topdown-wall"
    """MetaWorld v3 task."""
    algo: str = "drqv2"
    """``drqv2`` (model-free) or ``mbpo`` (DrQ-v2 on real + imagined transitions)."""
    total_frames: int = 30_000
    """Simulator frames of environment interaction (demonstrations not counted)."""
    action_repeat: int = 2
    """Simulator frames per agent step."""
    episode_steps: int = 100
    """Agent steps per episode."""
    image_size: int = 64
    """Frame height and width (corner camera)."""
    success_bonus: float = 10.0
    """Added to the reward of every successful step."""
    demos: int = 0
    """Expert episodes (MetaWorld's scripted policy) written to the real buffer before training."""
    demo_noise: float = 0.1
    """Std of the Gaussian noise on the experts' actions."""
    eval_every: int = 2_000
    """Frames between evaluations."""
    eval_episodes: int = 10
    """Episodes per evaluation (deterministic policy, the same starts every time)."""
    capacity: int = 0
    """Real transitions kept (0: all the run's, no overwriting)."""
    workers: int = 1
    """Environment processes of the collector (``Collector(num_collectors=workers)``)."""
    backend: str = "process"
    """Collector backend for ``workers > 1``: ``process`` (one machine) or ``ray`` (a Ray cluster, the ``ray`` extra)."""
    ray_address: str = ""
    """``backend=ray``: the cluster's address (``ray.init(address=...)``; empty: a running local cluster or a new local instance)."""
    collect_steps: int = 10
    """Agent steps per worker between two rounds of updates (divides ``episode_steps``)."""
    checkpoint_every: int = 10_000
    """Frames between saves of the resumable state (at the first episode boundary after)."""
    log_every: int = 1_000
    """Frames between training scalars in the CSV log."""
    seed: int = 0
    device: str = "cpu"
    """Where the agent and the world model train (the envs run on the CPU)."""
    out: str = ""
    """Output folder (default ``outputs/mbpo_metaworld/<task>/<algo>[_<world_model>]/seed<seed>``)."""
    resume: bool = False
    """Continue from ``<out>/state`` after an interruption."""
    progress: bool = True
    """tqdm progress bar."""
    logger: str = "csv"
    """Where the scalars go: ``csv`` (``<out>/logs/``), ``tensorboard``, ``wandb`` or ``mlflow`` (TorchRL's loggers)."""
    agent: DrQV2Config = field(default_factory=DrQV2Config.cpu)
    """DrQ-v2's hyperparameters (``agent.hidden_dim=``, ``agent.batch_size=``, ...)."""
    mbpo: MBPOConfig = field(default_factory=MBPOConfig.cpu)
    """The world model, its objective and its schedule (``mbpo.loss.kind=``, ``mbpo.horizon=``, ``mbpo.model.*``, ...)."""

    @classmethod
    def debug(cls) -> "RLConfig":
        """Seconds on a CPU: 4 short episodes, tiny networks, every code path."""
        return cls(preset="debug", total_frames=80, episode_steps=10, eval_every=40, eval_episodes=1, collect_steps=5,
                   checkpoint_every=40, log_every=20, agent=DrQV2Config.debug(), mbpo=MBPOConfig.debug())

    @classmethod
    def cpu(cls) -> "RLConfig":
        """The CPU scale of ``benchmarks/mbpo.py``: 30k frames, smaller heads and batches."""
        return cls()

    @classmethod
    def paper(cls) -> "RLConfig":
        """The peers' protocol: 260k frames (100k with ``demos=5``), 20 evaluation episodes
        every 2,000 frames, DrQ-v2's sizes, an update every agent step (a GPU job)."""
        return cls(preset="paper", total_frames=260_000, eval_episodes=20, collect_steps=1, checkpoint_every=20_000,
                   device="cuda", agent=DrQV2Config.paper(), mbpo=MBPOConfig.paper())

    def default_out(self) -> str:
        name = self.algo if self.algo == "drqv2" else f"{self.algo}_{self.mbpo.loss.kind}"
        return f"outputs/mbpo_metaworld/{self.task}/{name}/seed{self.seed}"

    def validate(self) -> "RLConfig":
        if self.algo not in ALGOS:
            raise ValueError(f"algo={self.algo!r}: choose {' or '.join(ALGOS)}")
        check_logger(self.logger)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r}: choose {' or '.join(BACKENDS)}")
        for name in ("total_frames", "action_repeat", "episode_steps", "image_size", "eval_every", "workers",
                     "collect_steps", "checkpoint_every", "log_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.demos < 0 or self.eval_episodes < 0 or self.capacity < 0:
            raise ValueError("demos, eval_episodes and capacity must be >= 0")
        if self.episode_steps % self.collect_steps:
            raise ValueError(f"collect_steps={self.collect_steps} must divide episode_steps={self.episode_steps} "
                             "(checkpoints are taken between episodes)")
        need = self.agent.frame_stack - 1 + self.agent.n_step
        if self.episode_steps < need:
            raise ValueError(f"episode_steps={self.episode_steps} is shorter than frame_stack - 1 + n_step = {need}")
        if self.algo == "mbpo":
            c = self.mbpo.model.context_frames
            need = max(c - 1 + self.mbpo.train_horizon, self.agent.frame_stack, c)
            if self.episode_steps < need:
                raise ValueError(f"episode_steps={self.episode_steps} is shorter than the world model's clips ({need})")
            if self.mbpo.horizon < self.agent.n_step:
                raise ValueError(f"mbpo.horizon={self.mbpo.horizon} < agent.n_step={self.agent.n_step}: an imagined rollout must "
                                 "hold at least one n-step transition")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def sync(self) -> None:
        """Set the fields other options determine (the world model's window, :data:`DERIVED`)."""
        self.mbpo.sync()


PRESETS = {"debug": RLConfig.debug, "cpu": RLConfig.cpu, "paper": RLConfig.paper}


DERIVED = {f"mbpo.{key}": why for key, why in MBPO_DERIVED.items()}
"""Keys that other options determine: setting one is an error that says which."""


def parse_overrides(argv: Sequence[str]) -> RLConfig:
    """``["key=value", ...]`` -> a validated :class:`RLConfig`; ``preset=`` (default ``cpu``) is applied first."""
    return parse(argv, PRESETS, default="cpu", fixed=DERIVED).validate()

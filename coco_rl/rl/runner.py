"""The DrQ-v2 / MBPO training loop on one MetaWorld task, resumable.

:func:`run` builds the env (:func:`~coco_rl.rl.env.make_metaworld_env`), the agent
(:class:`~coco_rl.rl.drqv2.DrQV2Agent`), the real replay storage and, for MBPO, the world
model (:class:`~coco_rl.rl.mbpo.WorldModelLearner`) and the imagined storage; optionally
writes expert demonstrations; then iterates a TorchRL ``Collector``:

1. the batch (``workers x collect_steps`` agent steps; uniform random actions for the
   first ``seed_frames``, through the collector's ``init_random_frames``) goes to the
   real storage, episode by episode;
2. the exploration schedule advances to the frame count;
3. after the seed frames, MBPO trains the world model (``pretrain_updates`` once, then a
   transformer update every ``transformer_every`` frames and a tokenizer update every
   ``tokenizer_every``) and imagines ``rollouts`` rollouts every ``rollout_every`` frames;
4. ``updates_per_step`` agent updates per agent step, on real batches (DrQ-v2) or on
   batches with ``imagined_fraction`` of imagined transitions (MBPO);
5. the new weights go to the collector's workers; every ``eval_every`` frames the
   deterministic policy is evaluated on ``eval_episodes`` episodes (the same starts
   every time); every ``checkpoint_every`` frames, at an episode boundary, the state is
   saved.

Multi-process and Ray collection are the same ``Collector`` with ``num_collectors`` and
``backend``: environment stepping scales out, the learner stays in this process.

Outputs under ``out``: ``metrics.json`` (the evaluation history, the final evaluation,
the throughput), ``logs/`` (the scalars of TorchRL's logger ``logger=``, CSV by default), ``success.png`` (the success
curve), for MBPO ``world_model/`` (the trained world model as a checkpoint folder:
``CoCoWorldModelEnv(out / "world_model")``, :func:`export_world_model` for a run's latest
state) and ``state/`` (the resumable state: agent, optimisers, world model, both replay
storages, counters; safetensors, JSON and memmaps, never a pickle; written atomically).
A resumed run continues from the saved state with freshly reset environments: it matches
the uninterrupted run in every saved quantity but not bit for bit (the envs' simulator
states and the collector's random draws are not saved). A fresh run is bit for bit the
same for one seed, options and torch thread count (not with the Ray backend, whose workers'
generators the collector does not seed).
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections import defaultdict
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm.auto import tqdm

from ..cli import flatten_dict
from ..io import read_json, write_json
from ..loggers import make_logger
from ..models import CoCoWorldModel, load_checkpoint, save_checkpoint
from ..train_state import config_differences as _differences
from ..train_state import load_tensors, read_train_state, rng_state, save_train_state, set_rng_state
from .config import RLConfig
from .drqv2 import DrQV2Agent
from .env import STACK, make_metaworld_env, metaworld_env_fn
from .mbpo import IMAGINED_KEYS, MBPOConfig, WorldModelLearner, model_weights, world_model_config
from .replay import EpisodeWriter, load_storage, make_storage, save_storage, transition_buffer

__all__ = ["run", "evaluate", "collect_demos", "check_task", "format_history", "save_success_curve",
           "export_world_model", "WORLD_MODEL_DIR"]

WORLD_MODEL_DIR = "world_model"
"""The folder of an MBPO run's ``out`` that holds its world model as a checkpoint."""

AGENT_KEYS = (STACK, "action", ("next", STACK), ("next", "reward"), ("next", "done"), ("next", "terminated"),
              "steps_to_next_obs")
# fields a resumed run may change; any other difference means another experiment
_RESUMABLE = {"resume", "progress", "logger", "total_frames", "workers", "backend", "ray_address", "device", "out", "eval_every",
              "eval_episodes", "checkpoint_every", "log_every"}


# the counterfactual terms' options, which a baseline world model never reads
_COCO_ONLY = ("lambda_cyc", "lambda_zero", "lambda_mir", "cf_fraction", "cf_warmup", "cycle_context", "cycle_target")


def _unused_options(flat: dict) -> set[str]:
    """The flat config keys that do not change a run of ``flat``'s ``algo`` and world model: a
    default changed since a DrQ-v2 or baseline-MBPO run's state was written must not stop it."""
    if flat.get("algo") == "drqv2":
        return {k for k in flat if k.startswith("mbpo.")}
    if flat.get("mbpo.loss.kind") == "baseline":
        return {f"mbpo.loss.{k}" for k in _COCO_ONLY}
    return set()


def check_task(task: str) -> str:
    """``task`` if MetaWorld has it with a scripted expert, else a ``ValueError`` naming it."""
    from ..envs.metaworld import metaworld_task_names

    name = task.strip()
    for suffix in ("-v3", "-v2"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    known = metaworld_task_names()
    if name not in known:
        raise ValueError(f"task={task!r} is not a MetaWorld v3 task with a scripted expert; tasks are: {', '.join(known)}")
    return name


def _seed(base: int, block: int, i: int) -> int:
    # disjoint seed blocks: collection, demonstrations, evaluation never share a start
    return base * 10**6 + block * 10**5 + i


def evaluate(env, policy, episodes: int, seed: int, steps: int) -> dict:
    """Success rate (success at any step), mean return and final-step success of
    ``episodes`` deterministic episodes, episode ``i`` from the env seed ``_seed(seed, 3, i)``."""
    if episodes == 0:
        return {"success_rate": float("nan"), "return": float("nan"), "final_success_rate": float("nan")}
    success, final, returns = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for i in range(episodes):
            env.set_seed(_seed(seed, 3, i))
            td = env.rollout(steps, policy, break_when_any_done=True)
            s = td.get(("next", "success"))
            success.append(s.any())
            final.append(s[-1].any())
            returns.append(td.get(("next", "reward")).sum())
    return {"success_rate": float(torch.stack(success).float().mean()), "return": float(torch.stack(returns).mean()),
            "final_success_rate": float(torch.stack(final).float().mean())}


def collect_demos(env, task: str, episodes: int, seed: int, noise: float, steps: int) -> tuple[TensorDict, float]:
    """``episodes`` episodes of MetaWorld's scripted expert (:class:`~coco_rl.envs.MetaWorldExpertPolicy`,
    Gaussian noise ``noise``) on ``env``: ``[episodes, steps]`` and their success rate."""
    from ..envs.metaworld import MetaWorldExpertPolicy

    expert = MetaWorldExpertPolicy(task, noise=noise)
    out = []
    for i in range(episodes):
        s = _seed(seed, 2, i)
        env.set_seed(s)
        expert.reseed([s, 1])
        out.append(env.rollout(steps, expert, break_when_any_done=True))
    demos = torch.stack(out)
    return demos, float(demos.get(("next", "success")).any(1).float().mean())


def format_history(history: list[dict]) -> str:
    """The evaluation table: one row per evaluation.

    Examples:
        >>> print(format_history([{"frames": 2000, "success_rate": 0.5, "final_success_rate": 0.4, "return": 812.3}]))
           frames  success  final    return
             2000    0.500  0.400     812.3
    """
    lines = [f"{'frames':>9} {'success':>8} {'final':>6} {'return':>9}"]
    for h in history:
        lines.append(f"{h['frames']:>9} {h['success_rate']:>8.3f} {h['final_success_rate']:>6.3f} {h['return']:>9.1f}")
    return "\n".join(lines)


def save_success_curve(history: list[dict], path: Path, title: str) -> Path:
    from ..viz import _pyplot
    from ..io import atomic_file

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([h["frames"] for h in history], [h["success_rate"] for h in history], marker="o", ms=3)
    ax.set_xlabel("frames")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def ray_options(cfg: RLConfig) -> dict:
    """``backend_options`` of a Ray ``Collector``: the cluster address (TorchRL's defaults otherwise:
    one CPU and 2 GiB per worker, a GPU share only where CUDA is present)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise ImportError('backend=ray needs Ray: pip install "coco_rl[ray]" (or pip install ray)')
    return {"ray_init_config": {"address": cfg.ray_address}} if cfg.ray_address else {}


def config_differences(saved: dict, cfg: RLConfig) -> str:
    """The options that make a run recorded with config ``saved`` (its ``metrics.json`` or
    state's ``"config"``) another run than ``cfg``'s, as ``"key=old there, new here"`` pairs
    joined by commas; ``""`` when it is the same run. Options that only say where or how long
    a run goes (``out``, ``total_frames``, ``workers``, ...) and options the run's algorithm
    never reads do not count; an option added since ``saved`` was written ran at its default.

    Examples:
        >>> from coco_rl.rl.config import parse_overrides
        >>> a = parse_overrides(["preset=debug", "algo=drqv2"])
        >>> config_differences(a.to_dict(), parse_overrides(["preset=debug", "algo=drqv2", "out=elsewhere"]))
        ''
        >>> config_differences(a.to_dict(), parse_overrides(["preset=debug", "algo=drqv2", "seed=3"]))
        'seed=0 there, 3 here'
    """
    if isinstance(saved.get("mbpo"), dict):  # a record written before MBPO's config was composed: its names now
        saved = {**saved, "mbpo": MBPOConfig.from_dict(saved["mbpo"]).to_dict()}
    return _differences(saved, cfg.to_dict(), ignore=_resumable(cfg), defaults=type(cfg)().to_dict())


def _resumable(cfg: RLConfig) -> set[str]:
    """The flat config keys a resumed run of ``cfg`` may change."""
    return _RESUMABLE | _unused_options(flatten_dict(cfg.to_dict()))


def export_world_model(run_dir: str | Path, path: str | Path | None = None, *, device=None) -> Path:
    """Write the world model of an MBPO run's latest saved state (``<run_dir>/state``, also
    of a run still going or interrupted) as a checkpoint folder, ``<run_dir>/world_model``
    unless ``path`` is given; returns the folder. Reads safetensors and JSON only.

    Examples:
        >>> import tempfile
        >>> from coco_rl.rl.runner import export_world_model
        >>> export_world_model(tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        FileNotFoundError: ... has no saved RL state (state/state.json): not a run directory
    """
    run_dir = Path(run_dir)
    state_file = run_dir / "state" / "state.json"
    if not state_file.is_file():
        raise FileNotFoundError(f"{run_dir} has no saved RL state (state/state.json): not a run directory")
    state = read_json(state_file, what="RL train state")
    config = state.get("config", {})
    if config.get("algo") != "mbpo":
        raise ValueError(f"{run_dir} is a {config.get('algo')!r} run; only MBPO runs have a world model")
    if (run_dir / "state" / WORLD_MODEL_DIR).is_dir():
        model = load_checkpoint(run_dir / "state" / WORLD_MODEL_DIR, device=device)
    else:
        model = _legacy_world_model(run_dir / "state", config, device)
    return save_checkpoint(model, Path(path) if path is not None else run_dir / WORLD_MODEL_DIR,
                           training=_world_model_meta(config, state["frames"]))


def _legacy_world_model(state_dir: Path, config: dict, device) -> CoCoWorldModel:
    """The world model of a state written before the train-state format (its weights as
    ``model.``-prefixed tensors in ``world_model.safetensors``)."""
    # options added since the state was written take their defaults (as they ran there)
    model = CoCoWorldModel(world_model_config(MBPOConfig.from_dict(config["mbpo"])), device=device)
    model.load_state_dict(model_weights(load_tensors(state_dir / "world_model.safetensors", device or "cpu")))
    return model


def _world_model_meta(config: dict, frames: int) -> dict:
    return {"source": "mbpo", "task": config["task"], "objective": MBPOConfig.from_dict(config["mbpo"]).loss.kind,
            "frames": frames, "seed": config["seed"], "action_repeat": config["action_repeat"]}


def _crossings(before: int, after: int, every: int) -> int:
    return after // every - before // every


class _Run:
    """The state of one run and the pieces that act on it."""

    def __init__(self, cfg: RLConfig):
        self.cfg = cfg
        self.out = Path(cfg.out or cfg.default_out())
        self.device = torch.device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.env_kwargs = dict(action_repeat=cfg.action_repeat, episode_steps=cfg.episode_steps,
                               frame_stack=cfg.agent.frame_stack, image_size=cfg.image_size,
                               success_bonus=cfg.success_bonus)
        self.eval_env = make_metaworld_env(cfg.task, device=self.device, **self.env_kwargs)
        s = cfg.image_size
        self.agent = DrQV2Agent(self.eval_env.action_spec, (3, s, s), cfg.agent, device=self.device, seed=cfg.seed)
        self.total_steps = math.ceil(cfg.total_frames / cfg.action_repeat)
        capacity = cfg.capacity or self.total_steps + cfg.workers * cfg.collect_steps + cfg.demos * cfg.episode_steps
        self.real = EpisodeWriter(make_storage(capacity))
        a = cfg.agent
        self.real_rb = transition_buffer(self.real.storage, a.batch_size, a.frame_stack, a.n_step, a.gamma)
        self.learner = self.imagined = None
        if cfg.algo == "mbpo":
            self.learner = WorldModelLearner(self.real.storage, cfg.mbpo, frame_stack=a.frame_stack, image_size=s,
                                             device=self.device, seed=cfg.seed)
            self.imagined = EpisodeWriter(make_storage(cfg.mbpo.imagined_capacity), keys=IMAGINED_KEYS)
            # mixed batches: one buffer per share, each with its own batch size
            n_imagined = round(a.batch_size * cfg.mbpo.imagined_fraction)
            self.mixed_rbs = [transition_buffer(w.storage, n, a.frame_stack, a.n_step, a.gamma)
                              for w, n in ((self.real, a.batch_size - n_imagined), (self.imagined, n_imagined)) if n]
        self.frames = 0  # environment frames (action repeat included), demonstrations excluded
        self.history: list[dict] = []
        self.pretrained = False
        self.resumes = 0
        self.elapsed = 0.0  # seconds of the training loop in earlier sessions
        self.session_start = time.perf_counter()
        self.pending_save = False
        self.demo_success = None
        self.last_metrics: dict[str, torch.Tensor] = {}
        self.seconds: dict[str, float] = defaultdict(float)  # this session's loop time by part

    @contextlib.contextmanager
    def timed(self, part: str):
        """Add the block's wall time to ``seconds[part]`` (where a run's time goes)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[part] += time.perf_counter() - t0

    # ------------------------------------------------------------------ checkpoints
    @property
    def state_path(self) -> Path:
        return self.out / "state"

    def save(self) -> None:
        """The run's state (:mod:`coco_rl.train_state`): the agent's weights and generators, every
        optimiser, both replay storages, for MBPO the world model (a checkpoint folder) and its
        learner's reward range, the counters and the config."""
        models, tensors, folders = {}, {"agent": {**self.agent.state_dict(), **rng_state(),
                                                  "augment.rng": self.agent.augment.generator.get_state()}}, {}
        optimizers = {f"agent_{name}": opt for name, opt in self.agent.optimizers().items()}
        folders["real"] = functools.partial(save_storage, self.real)
        if self.learner is not None:
            models[WORLD_MODEL_DIR] = self.learner.model
            tensors["learner"] = self.learner.extra_state()
            optimizers.update({f"wm_{name}": opt for name, opt in self.learner.optimizers().items()})
            folders["imagined"] = functools.partial(save_storage, self.imagined)
        save_train_state(self.state_path, config=self.cfg.to_dict(), models=models, tensors=tensors,
                         optimizers=optimizers, folders=folders, progress={
            "frames": self.frames, "agent_frames": self.agent.frames, "agent_updates": self.agent.updates,
            "history": self.history, "pretrained": self.pretrained, "resumes": self.resumes,
            "elapsed": self.elapsed + time.perf_counter() - self.session_start, "demo_success": self.demo_success,
            "wm_updates": self.learner.updates if self.learner is not None else None})

    def load(self) -> None:
        """Continue from :meth:`save`'s state, refused (naming the options) if another configuration wrote it."""
        state = read_train_state(self.state_path, config=self.cfg.to_dict(), ignore=_resumable(self.cfg),
                                 defaults=type(self.cfg)().to_dict())
        tensors = state.tensors("agent", self.device)
        self.agent.load_state_dict({k: v for k, v in tensors.items() if not k.startswith(("rng.", "augment."))})
        set_rng_state({k: v for k, v in tensors.items() if k.startswith("rng.")})
        self.agent.augment.generator.set_state(tensors["augment.rng"].cpu())
        for name, opt in self.agent.optimizers().items():
            state.load_optimizer(f"agent_{name}", opt)
        load_storage(self.real, state.folder("real"))
        progress = state.progress
        if self.learner is not None:
            state.load_model(WORLD_MODEL_DIR, self.learner.model)
            self.learner.load_extra_state(state.tensors("learner", self.device))
            for name, opt in self.learner.optimizers().items():
                state.load_optimizer(f"wm_{name}", opt)
            load_storage(self.imagined, state.folder("imagined"))
            self.learner.updates = progress["wm_updates"]
        self.frames = progress["frames"]
        self.agent.frames, self.agent.updates = progress["agent_frames"], progress["agent_updates"]
        self.agent.loss.policy_noise = self.agent.stddev()
        self.history = progress["history"]
        self.pretrained = progress["pretrained"]
        self.resumes = progress["resumes"] + 1
        self.elapsed = progress["elapsed"]
        self.demo_success = progress["demo_success"]

    # ------------------------------------------------------------------ pieces
    def collector(self):
        cfg = self.cfg
        done_steps = self.frames // cfg.action_repeat
        fpb = cfg.workers * cfg.collect_steps
        remaining = max(fpb, math.ceil((self.total_steps - done_steps) / fpb) * fpb)
        seed_steps = math.ceil(cfg.agent.seed_frames / cfg.action_repeat)
        random_steps = max(0, math.ceil((seed_steps - done_steps) / fpb) * fpb)
        kwargs = dict(frames_per_batch=fpb, total_frames=remaining, init_random_frames=random_steps or None,
                      policy_device=self.device, env_device="cpu", storing_device="cpu")
        local = dict(auto_register_policy_transforms=False)  # the policy is stateless: no InitTracker
        # Each worker's env is seeded when it is built: a Collector resets its env on
        # construction, and the single-process one does not reset again after set_seed, so
        # that first episode's object and goal positions came from an unseeded draw and two
        # runs of one seed differed (docs/rl.md, "Reproducible runs").
        seed = _seed(cfg.seed, 1, self.resumes * 1_000)
        env_fns = [metaworld_env_fn(cfg.task, seed=seed + i, **self.env_kwargs) for i in range(cfg.workers)]
        if cfg.workers == 1 and cfg.backend == "process":
            return Collector(env_fns[0], self.agent.policy, **kwargs, **local)
        if cfg.backend == "process":
            # workers copy the weights when update_policy_weights_() says so, never mid-step
            schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
            collector = Collector(env_fns, self.agent.policy, num_collectors=cfg.workers, sync=True,
                                  weight_sync_schemes=schemes, **kwargs, **local)
            # also seeds each worker's torch and numpy generators (its seed-phase random
            # actions), then resets the envs
            collector.set_seed(seed)
            return collector
        return Collector(env_fns, self.agent.policy, num_collectors=cfg.workers, backend="ray", sync=True,
                         backend_options={**ray_options(cfg), "collector_kwargs": local}, **kwargs)

    def world_model_step(self, before: int, after: int) -> None:
        cfg, m = self.cfg.mbpo, self.learner
        if not self.pretrained:
            with self.timed("wm_pretrain"):
                for _ in range(cfg.pretrain_updates):
                    self.last_metrics["wm/psnr"] = m.update_tokenizer()["psnr"]
                    self.last_metrics.update({f"wm/{k}": v for k, v in m.update_transformer().items()})
            self.pretrained = True
            with self.timed("imagine"):
                m.imagine(self.agent.policy, self.imagined)
            return
        with self.timed("wm_tokenizer"):
            for _ in range(_crossings(before, after, cfg.tokenizer_every)):
                out = m.update_tokenizer()
                self.last_metrics["wm/psnr"] = out["psnr"]
        with self.timed("wm_transformer"):
            for _ in range(_crossings(before, after, cfg.transformer_every)):
                out = m.update_transformer()
                self.last_metrics.update({f"wm/{k}": v for k, v in out.items()})
        with self.timed("imagine"):
            for _ in range(_crossings(before, after, cfg.rollout_every)):
                m.imagine(self.agent.policy, self.imagined)

    def agent_batch(self) -> TensorDictBase:
        """Real transitions, or (MBPO, once something is imagined) real and imagined ones."""
        if self.imagined is None or self.imagined.next_episode == 0:
            return self.real_rb.sample().select(*AGENT_KEYS)
        return torch.cat([rb.sample().select(*AGENT_KEYS) for rb in self.mixed_rbs], 0)

    def evaluate(self) -> dict:
        row = {"frames": self.frames, **evaluate(self.eval_env, self.agent.policy, self.cfg.eval_episodes,
                                                 self.cfg.seed, self.cfg.episode_steps)}
        self.history.append(row)
        for k in ("success_rate", "return", "final_success_rate"):
            self.logger.log_scalar(f"eval/{k}", row[k], step=self.frames)
        return row

    # ------------------------------------------------------------------ loop
    def train(self) -> dict:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        self.logger = make_logger(cfg.logger, self.out)
        if cfg.demos and not len(self.real.storage):
            with self.timed("demos"):
                demos, self.demo_success = collect_demos(self.eval_env, cfg.task, cfg.demos, cfg.seed, cfg.demo_noise,
                                                         cfg.episode_steps)
            self.real.add_episodes(demos.to("cpu"))
        if not self.history:
            self.evaluate()  # the untrained policy: the curve's first point
        seed_frames = cfg.agent.seed_frames
        bar = tqdm(total=self.total_steps * cfg.action_repeat, initial=self.frames, unit="frame",
                   desc=f"{cfg.algo} {cfg.task}", disable=not cfg.progress)
        self.session_start, session_frames = time.perf_counter(), 0
        collector = self.collector() if self.frames < self.total_steps * cfg.action_repeat else None
        waited = time.perf_counter()
        try:
            for batch in collector if collector is not None else ():  # no bool(): RayCollector has no __len__
                self.seconds["collect"] += time.perf_counter() - waited
                before = self.frames
                steps = batch.numel()
                self.frames += steps * cfg.action_repeat
                session_frames += steps * cfg.action_repeat
                self.real.extend(batch)
                self.agent.set_frames(self.frames)
                if self.frames >= seed_frames and self.real.next_episode > 0:
                    if self.learner is not None:
                        self.world_model_step(max(before, seed_frames), self.frames)
                    with self.timed("agent_updates"):
                        for _ in range(steps * cfg.agent.updates_per_step):
                            self.last_metrics.update(self.agent.update(self.agent_batch()).items())
                collector.update_policy_weights_()
                if _crossings(before, self.frames, cfg.log_every) and self.last_metrics:
                    # the only host syncs of the loop: once per log_every frames
                    for k, v in self.last_metrics.items():
                        self.logger.log_scalar(k if "/" in k else f"train/{k}", float(v), step=self.frames)
                    self.logger.log_scalar("train/stddev", self.agent.stddev(), step=self.frames)
                    fps = session_frames / max(1e-9, time.perf_counter() - self.session_start)
                    self.logger.log_scalar("train/frames_per_second", fps, step=self.frames)
                if _crossings(before, self.frames, cfg.eval_every):
                    with self.timed("evaluate"):
                        row = self.evaluate()
                    bar.set_postfix(success=f"{row['success_rate']:.2f}")
                self.pending_save |= bool(_crossings(before, self.frames, cfg.checkpoint_every))
                if self.pending_save and self.real.pending == 0:  # between episodes: nothing half-written
                    with self.timed("save"):
                        self.save()
                    self.pending_save = False
                bar.update(steps * cfg.action_repeat)
                waited = time.perf_counter()
        finally:
            if collector is not None:
                collector.shutdown()
            bar.close()
        session_seconds = time.perf_counter() - self.session_start
        if not self.history or self.history[-1]["frames"] != self.frames:
            self.evaluate()
        self.save()
        return self.finish(session_frames, session_seconds)

    def finish(self, session_frames: int, session_seconds: float) -> dict:
        cfg = self.cfg
        result = {
            "task": cfg.task, "algo": cfg.algo, "world_model": cfg.mbpo.loss.kind if cfg.algo == "mbpo" else None,
            "frames": self.frames, "final": self.history[-1], "history": self.history,
            "frames_per_second": session_frames / session_seconds if session_frames else None,
            "session_seconds": session_seconds, "seconds_all_sessions": self.elapsed + session_seconds,
            "session_seconds_by_part": dict(sorted(self.seconds.items())),
            "resumes": self.resumes, "demo_success_rate": self.demo_success,
            "agent_updates": self.agent.updates,
            "world_model_updates": self.learner.updates if self.learner is not None else None,
            "imagined_transitions": len(self.imagined.storage) if self.imagined is not None else None,
            "config": cfg.to_dict(),
        }
        if self.learner is not None:
            save_checkpoint(self.learner.model, self.out / WORLD_MODEL_DIR,
                            training=_world_model_meta(cfg.to_dict(), self.frames))
        write_json(self.out / "metrics.json", result, default=float)
        title = f"{cfg.task}: {cfg.algo}" + (f" ({cfg.mbpo.loss.kind} world model)" if cfg.algo == "mbpo" else "")
        save_success_curve(self.history, self.out / "success.png", title)
        return result

    def close(self) -> None:
        self.eval_env.close()


def run(cfg: RLConfig) -> dict:
    """Train (or continue, with ``cfg.resume``) one run; returns what ``metrics.json`` holds."""
    cfg.validate()
    check_task(cfg.task)
    r = _Run(cfg)
    try:
        if (r.state_path / "state.json").exists():
            if not cfg.resume:
                raise FileExistsError(f"{r.state_path} holds a run: resume=true to continue it, or another out=")
            r.load()
        return r.train()
    finally:
        r.close()

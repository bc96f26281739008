"""MetaWorld trajectory datasets: MetaWorld's scripted experts with Gaussian action noise,
rendered by :class:`~coco_rl.envs.metaworld.MetaWorldPixelEnv`, written with
:func:`~coco_rl.data.trajectories.write_trajectories` (source ``"metaworld"``).

```bash
python -m coco_rl.data.metaworld --root data/metaworld --episodes 10 --test-episodes 2 --val-episodes 2 --noise 0.1
```

Every task runs ``episodes_per_task`` train, ``test_episodes_per_task`` test and
``val_episodes_per_task`` val episodes of ``max_steps`` steps (truncated, MetaWorld's tasks
never terminate). The action of each step is the expert's, clipped to [-1, 1], plus
``N(0, noise^2)`` noise, clipped to [-1, 1] again: exactly the action applied and recorded.
Episode ``i`` of task ``k`` uses the env / noise seed ``seed * 10**7 + k * 10**4 + 2 * i`` in
train, ``... + 1`` in test and ``10**12 + seed * 10**7 + k * 10**4 + i`` in val, so the splits
never share a seed (and so never a start configuration), and the same arguments give
identical data. Val episodes are collected after a task's others: their number never
changes the train and test data. Choices (options, step counts) are made on ``val``;
``test`` is scored once, by the final evaluation.

Per transition, on top of the trajectory contract (``pixels``, ``action`` ``[4]``,
``("next", "pixels" | "reward" | "done" | "terminated" | "truncated")``, ``episode``,
``step``):

==========================  ===============  =============================================
key                         shape / dtype    meaning
==========================  ===============  =============================================
``("next", "success")``     ``[1]`` bool     MetaWorld's success flag after the step
``task``                    ``[]`` int64     index into ``metadata["info"]["tasks"]``
``state``                   ``[39]`` float32 MetaWorld's observation at ``t`` (goal observable)
``("next", "state")``       ``[39]`` float32 ... at ``t + 1``
==========================  ===============  =============================================

``metadata["info"]`` records the collection parameters, the tasks, the episode seeds,
per-task success rates (``success_rate``: success at any step; ``final_success_rate``: at
the last step), the library versions and the collection speed (``frames_per_second``:
rendered frames, resets included, per second of the collection loop, one process).

Examples:
    >>> import pytest, tempfile; _ = pytest.importorskip("metaworld")
    >>> from coco_rl.data import TrajectoryDataset
    >>> from coco_rl.data.metaworld import collect_metaworld
    >>> root = collect_metaworld(tempfile.mkdtemp() + "/mw", tasks=["reach"], episodes_per_task=1,
    ...                          test_episodes_per_task=1, max_steps=3, progress=False)
    >>> ds = TrajectoryDataset(root, "train")
    >>> len(ds), ds.data["pixels"].shape, ds.data["next", "success"].shape, ds.metadata["info"]["tasks"]
    (3, torch.Size([3, 3, 64, 64]), torch.Size([3, 1]), ['reach'])
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Sequence

import torch
from tqdm.auto import tqdm

from .trajectories import make_trajectory, write_trajectories

__all__ = ["PAPER_TASKS", "collect_metaworld", "episode_seed", "VAL_SEED_OFFSET", "main"]

PAPER_TASKS = (
    "button-press-topdown-wall",
    "coffee-push",
    "door-lock",
    "hammer",
    "handle-pull-side",
    "plate-slide",
)
"""The six MetaWorld tasks of the paper."""

SPLITS = ("train", "test", "val")
_MAX_EPISODES = 5_000  # per task and split: keeps the seed blocks disjoint
_MAX_TASKS = 1_000
VAL_SEED_OFFSET = 10**12
"""The first val episode seed: above every train / test seed (``seed < MAX_SEED``)."""
MAX_SEED = VAL_SEED_OFFSET // 10**7
"""Base seeds are below this, so train and test seeds stay below ``VAL_SEED_OFFSET``."""


def episode_seed(seed: int, task_index: int, split: str, i: int) -> int:
    """The env and noise seed of episode ``i`` of task ``task_index`` in ``split``: even in
    train, odd in test, one block of 10,000 per task and of 10,000,000 per ``seed``; val
    seeds are the same blocks shifted by ``VAL_SEED_OFFSET`` (``10**12``).

    Examples:
        >>> [episode_seed(1, 2, split, 3) for split in SPLITS]
        [10020006, 10020007, 1000010020003]
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not 0 <= i < _MAX_EPISODES or not 0 <= task_index < _MAX_TASKS or not 0 <= seed < MAX_SEED:
        raise ValueError(f"need 0 <= i < {_MAX_EPISODES}, 0 <= task_index < {_MAX_TASKS}, 0 <= seed < {MAX_SEED}; "
                         f"got i={i}, task_index={task_index}, seed={seed}")
    if split == "val":
        return VAL_SEED_OFFSET + seed * 10**7 + task_index * 10**4 + i
    return seed * 10**7 + task_index * 10**4 + 2 * i + (split == "test")


def _version(name: str) -> str | None:
    try:
        return importlib_metadata.version(name)
    except importlib_metadata.PackageNotFoundError:
        return None


def _episode(env, policy, ep_seed: int, task_index: int):
    """One episode as a trajectory in the data contract, and its rendered frame count."""
    env.set_seed(ep_seed)
    policy.reseed([ep_seed, 1])  # the noise stream, independent of the env's
    td = env.rollout(env.max_steps, policy, auto_reset=True, break_when_any_done=True)
    t = td.batch_size[0]
    frames = torch.cat([td["pixels"], td["next", "pixels"][-1:]], 0)
    traj = make_trajectory(
        frames,
        td["action"],
        td["next", "reward"],
        terminated=bool(td["next", "terminated"][-1]),
        extra={
            "next.success": td["next", "success"],
            "task": torch.full((t,), task_index, dtype=torch.int64),
            "state": td["state"],
            "next.state": td["next", "state"],
        },
    )
    return traj, t + 1


def collect_metaworld(
    root: str | os.PathLike,
    tasks: Sequence[str] = PAPER_TASKS,
    episodes_per_task: int = 10,
    test_episodes_per_task: int = 2,
    noise: float = 0.1,
    seed: int = 0,
    image_size: int = 64,
    max_steps: int = 100,
    camera: str = "corner",
    progress: bool = True,
    overwrite: bool = False,
    action_repeat: int = 1,
    explore: float = 0.0,
    explore_hold: int = 1,
    explore_scale: float = 1.0,
    val_episodes_per_task: int = 2,
) -> Path:
    """Collect noisy-expert MetaWorld episodes into a trajectory dataset at ``root``.

    Args:
        root: output folder (written atomically; an existing one needs ``overwrite=True``).
        tasks: MetaWorld v3 task names (``PAPER_TASKS`` by default); ``task`` ids index this list.
        episodes_per_task, test_episodes_per_task, val_episodes_per_task: episodes per task in
            ``train`` / ``test`` / ``val`` (0 test or val episodes: no such split). Val episodes
            have their own seeds and are collected after the others, so they never change the
            train and test data.
        noise: std of the Gaussian noise added to the expert's action.
        seed: base seed, ``0 <= seed < MAX_SEED`` (see :func:`episode_seed`).
        image_size: frame size (square).
        max_steps: steps per episode.
        action_repeat: simulator steps per recorded step (the RL recipes use 2: a world model
            for ``recipes/mbpo_metaworld.py mbpo.init=`` must see the same steps).
        explore: probability per step of a uniform random action in place of the noisy
            expert's (:class:`~coco_rl.envs.metaworld.MetaWorldExpertPolicy`); 0 keeps the
            expert-only data, whose actions are nearly a function of the state.
        explore_hold, explore_scale: steps each exploratory action is kept, and the factor on
            its ``dx, dy, dz`` (the policy's, as ``explore``).
        camera: MetaWorld camera (frames upright, see :class:`~coco_rl.envs.metaworld.MetaWorldPixelEnv`).
        progress: tqdm progress bar and a summary line at the end.
        overwrite: replace an existing dataset.

    Returns:
        ``root`` as a ``Path``.
    """
    from ..envs.metaworld import check_exploration

    tasks = [str(t) for t in tasks]
    counts = {"train": episodes_per_task, "test": test_episodes_per_task, "val": val_episodes_per_task}
    _check_collection(tasks, counts, noise, seed)
    check_exploration(explore, explore_hold, explore_scale)
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it")
    env_kw = {"image_size": image_size, "max_steps": max_steps, "camera": camera, "action_repeat": action_repeat}
    policy_kw = {"noise": noise, "explore": explore, "explore_hold": explore_hold, "explore_scale": explore_scale}
    run = _Collection({s: n for s, n in counts.items() if n > 0}, seed)
    bar = tqdm(total=len(tasks) * sum(counts.values()), desc="metaworld episodes", unit="ep", disable=not progress)
    start = time.perf_counter()
    for k, task in enumerate(tasks):
        run.task(k, task, env_kw, policy_kw, bar, start)
    bar.close()
    elapsed = time.perf_counter() - start
    info = {"tasks": tasks, "episodes_per_task": counts, **policy_kw, "seed": seed, **env_kw, **_collection_notes(),
            **run.record(elapsed)}
    write_trajectories(root, run.splits, source="metaworld", algebra="metaworld", info=info, overwrite=overwrite)
    if progress:
        run.report(root, elapsed)
    return root


def _check_collection(tasks: list[str], counts: dict, noise: float, seed: int) -> None:
    if not tasks:
        raise ValueError("tasks is empty")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks has duplicates: {tasks}")
    if counts["train"] < 1 or counts["test"] < 0 or counts["val"] < 0:
        raise ValueError(f"need episodes_per_task >= 1 and test_episodes_per_task, val_episodes_per_task >= 0, "
                         f"got {counts['train']}, {counts['test']}, {counts['val']}")
    if max(counts.values()) > _MAX_EPISODES:
        raise ValueError(f"at most {_MAX_EPISODES} episodes per task and split, got {counts}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    if not 0 <= seed < MAX_SEED:
        raise ValueError(f"seed must be in [0, {MAX_SEED}) (val seeds start at {VAL_SEED_OFFSET}), got {seed}")


def _collection_notes() -> dict:
    """The fixed facts of every collection recorded in ``metadata["info"]``: rendering, policy, layouts, versions."""
    return {
        "flip": "vertical",
        "render": {"shadows": False, "multisample": 0, "reflections": False,
                   "mujoco_gl": os.environ.get("MUJOCO_GL", "")},
        "policy": ("MetaWorld scripted expert, clip(clip(expert, -1, 1) + N(0, noise^2), -1, 1); "
                   "with probability explore per step U([-1, 1]^4) instead (dx, dy, dz times explore_scale), "
                   "kept for explore_hold steps"),
        "action_layout": ["dx", "dy", "dz", "gripper"],
        "state_observation": "MetaWorld 39-d, goal observable (MT1 setting)",
        "versions": {"metaworld": _version("metaworld"), "mujoco": _version("mujoco"),
                     "torchrl": _version("torchrl"), "python": platform.python_version()},
    }


class _Collection:
    """The episodes of a collection so far, per split, with their seeds and success flags."""

    def __init__(self, counts: dict, seed: int):
        self.counts, self.seed = counts, seed
        self.splits = {s: [] for s in SPLITS if s in counts}  # train, test, val: val last in every task
        self.seeds = {s: {} for s in self.splits}
        self.success = {s: {} for s in self.splits}
        self.final_success = {s: {} for s in self.splits}
        self.policies: dict = {}
        self.n_frames = 0

    def task(self, k: int, task: str, env_kw: dict, policy_kw: dict, bar, start: float) -> None:
        """Every split's episodes of task ``k``, in one environment."""
        from ..envs.metaworld import MetaWorldExpertPolicy, MetaWorldPixelEnv

        env = MetaWorldPixelEnv(task, **env_kw)
        policy = MetaWorldExpertPolicy(task, **policy_kw)
        self.policies[env.task] = type(policy.expert).__name__
        try:
            for split in self.splits:
                ep_seeds, ever, last = [], [], []
                for i in range(self.counts[split]):
                    s = episode_seed(self.seed, k, split, i)
                    traj, frames = _episode(env, policy, s, k)
                    self.splits[split].append(traj)
                    ep_seeds.append(s)
                    ever.append(bool(traj["next", "success"].any()))
                    last.append(bool(traj["next", "success"][-1]))
                    self.n_frames += frames
                    bar.update(1)
                    bar.set_postfix(task=env.task, fps=f"{self.n_frames / (time.perf_counter() - start):.0f}")
                self.seeds[split][task] = ep_seeds
                self.success[split][task] = sum(ever) / len(ever)
                self.final_success[split][task] = sum(last) / len(last)
        finally:
            env.close()

    def record(self, elapsed: float) -> dict:
        """What ``metadata["info"]`` records of the episodes: experts, seeds, success rates, speed."""
        return {"expert_classes": self.policies, "episode_seeds": self.seeds, "success_rate": self.success,
                "final_success_rate": self.final_success, "n_frames": self.n_frames, "elapsed_s": round(elapsed, 2),
                "frames_per_second": round(self.n_frames / elapsed, 1)}

    def report(self, root: Path, elapsed: float) -> None:
        print(f"MetaWorld: {self.n_frames} frames ({sum(len(v) for v in self.splits.values())} episodes) in "
              f"{elapsed:.1f}s = {self.n_frames / elapsed:.1f} frames/s -> {root}")
        for split in self.splits:
            rates = ", ".join(f"{t} {r:.2f}" for t, r in self.success[split].items())
            print(f"  {split} success rate: {rates}")


def main(argv: Sequence[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m coco_rl.data.metaworld",
                                     description="Collect noisy-expert MetaWorld pixel trajectories.")
    parser.add_argument("--root", required=True, help="output folder")
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS), help="MetaWorld v3 task names")
    parser.add_argument("--episodes", type=int, default=10, help="train episodes per task")
    parser.add_argument("--test-episodes", type=int, default=2, help="test episodes per task")
    parser.add_argument("--val-episodes", type=int, default=2, help="val episodes per task (0: no val split)")
    parser.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--camera", default="corner")
    parser.add_argument("--action-repeat", type=int, default=1, help="simulator steps per recorded step")
    parser.add_argument("--explore", type=float, default=0.0,
                        help="probability per step of a uniform random action instead of the expert's")
    parser.add_argument("--explore-hold", type=int, default=1, help="steps each exploratory action is kept")
    parser.add_argument("--explore-scale", type=float, default=1.0,
                        help="factor on the exploratory action's dx, dy, dz, in (0, 1]")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    return collect_metaworld(
        args.root, args.tasks, args.episodes, args.test_episodes, args.noise, args.seed,
        image_size=args.image_size, max_steps=args.max_steps, camera=args.camera,
        overwrite=args.overwrite, progress=not args.quiet, action_repeat=args.action_repeat,
        explore=args.explore, explore_hold=args.explore_hold, explore_scale=args.explore_scale,
        val_episodes_per_task=args.val_episodes,
    )


if __name__ == "__main__":
    main()

"""MetaWorld trajectory datasets: MetaWorld's scripted experts with Gaussian action noise,
rendered by :class:`~coco_rl.envs.metaworld.MetaWorldPixelEnv`, written with
:func:`~coco_rl.data.trajectories.write_trajectories` (source ``"metaworld"``).

```bash
python -m coco_rl.data.metaworld --root data/metaworld --episodes 10 --test-episodes 2 --noise 0.1
```

Every task runs ``episodes_per_task`` train and ``test_episodes_per_task`` test episodes
of ``max_steps`` steps (truncated, MetaWorld's tasks never terminate). The action of each
step is the expert's, clipped to [-1, 1], plus ``N(0, noise^2)`` noise, clipped to
[-1, 1] again: exactly the action applied and recorded. Episode ``i`` of task ``k`` uses
the env / noise seed ``seed * 10**7 + k * 10**4 + 2 * i`` in train and ``... + 1`` in test,
so the splits never share a seed (and so never a start configuration), and the same
arguments give identical data.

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

__all__ = ["PAPER_TASKS", "collect_metaworld", "episode_seed", "main"]

PAPER_TASKS = (
    "button-press-topdown-wall",
    "coffee-push",
    "door-lock",
    "hammer",
    "handle-pull-side",
    "plate-slide",
)
"""The six MetaWorld tasks of the paper."""

SPLITS = ("train", "test")
_MAX_EPISODES = 5_000  # per task and split: keeps the seed blocks disjoint
_MAX_TASKS = 1_000


def episode_seed(seed: int, task_index: int, split: str, i: int) -> int:
    """The env and noise seed of episode ``i`` of task ``task_index`` in ``split``: even in
    train, odd in test, one block of 10,000 per task and of 10,000,000 per ``seed``."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not 0 <= i < _MAX_EPISODES or not 0 <= task_index < _MAX_TASKS or seed < 0:
        raise ValueError(f"need 0 <= i < {_MAX_EPISODES}, 0 <= task_index < {_MAX_TASKS}, seed >= 0; "
                         f"got i={i}, task_index={task_index}, seed={seed}")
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
) -> Path:
    """Collect noisy-expert MetaWorld episodes into a trajectory dataset at ``root``.

    Args:
        root: output folder (written atomically; an existing one needs ``overwrite=True``).
        tasks: MetaWorld v3 task names (``PAPER_TASKS`` by default); ``task`` ids index this list.
        episodes_per_task, test_episodes_per_task: episodes per task in ``train`` / ``test``
            (``test_episodes_per_task=0`` writes only ``train``).
        noise: std of the Gaussian noise added to the expert's action.
        seed: base seed (see :func:`episode_seed`).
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
    from ..envs.metaworld import MetaWorldExpertPolicy, MetaWorldPixelEnv, check_exploration

    tasks = [str(t) for t in tasks]
    if not tasks:
        raise ValueError("tasks is empty")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks has duplicates: {tasks}")
    if episodes_per_task < 1 or test_episodes_per_task < 0:
        raise ValueError(f"need episodes_per_task >= 1 and test_episodes_per_task >= 0, got "
                         f"{episodes_per_task}, {test_episodes_per_task}")
    if max(episodes_per_task, test_episodes_per_task) > _MAX_EPISODES:
        raise ValueError(f"at most {_MAX_EPISODES} episodes per task and split")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    check_exploration(explore, explore_hold, explore_scale)
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it")
    counts = {"train": episodes_per_task, "test": test_episodes_per_task}
    splits = {s: [] for s in SPLITS if counts[s] > 0}
    seeds = {s: {} for s in splits}
    success = {s: {} for s in splits}
    final_success = {s: {} for s in splits}
    policies = {}
    n_frames = 0
    bar = tqdm(total=len(tasks) * sum(counts.values()), desc="metaworld episodes", unit="ep", disable=not progress)
    start = time.perf_counter()
    for k, task in enumerate(tasks):
        env = MetaWorldPixelEnv(task, image_size=image_size, max_steps=max_steps, camera=camera,
                                action_repeat=action_repeat)
        policy = MetaWorldExpertPolicy(task, noise=noise, explore=explore, explore_hold=explore_hold,
                                       explore_scale=explore_scale)
        policies[env.task] = type(policy.expert).__name__
        try:
            for split in splits:
                ep_seeds, ever, last = [], [], []
                for i in range(counts[split]):
                    s = episode_seed(seed, k, split, i)
                    traj, frames = _episode(env, policy, s, k)
                    splits[split].append(traj)
                    ep_seeds.append(s)
                    ever.append(bool(traj["next", "success"].any()))
                    last.append(bool(traj["next", "success"][-1]))
                    n_frames += frames
                    bar.update(1)
                    bar.set_postfix(task=env.task, fps=f"{n_frames / (time.perf_counter() - start):.0f}")
                seeds[split][task] = ep_seeds
                success[split][task] = sum(ever) / len(ever)
                final_success[split][task] = sum(last) / len(last)
        finally:
            env.close()
    bar.close()
    elapsed = time.perf_counter() - start
    fps = n_frames / elapsed
    info = {
        "tasks": tasks,
        "episodes_per_task": counts,
        "noise": noise,
        "explore": explore,
        "explore_hold": explore_hold,
        "explore_scale": explore_scale,
        "seed": seed,
        "image_size": image_size,
        "max_steps": max_steps,
        "action_repeat": action_repeat,
        "camera": camera,
        "flip": "vertical",
        "render": {"shadows": False, "multisample": 0, "reflections": False,
                   "mujoco_gl": os.environ.get("MUJOCO_GL", "")},
        "policy": ("MetaWorld scripted expert, clip(clip(expert, -1, 1) + N(0, noise^2), -1, 1); "
                   "with probability explore per step U([-1, 1]^4) instead (dx, dy, dz times explore_scale), "
                   "kept for explore_hold steps"),
        "expert_classes": policies,
        "action_layout": ["dx", "dy", "dz", "gripper"],
        "state_observation": "MetaWorld 39-d, goal observable (MT1 setting)",
        "episode_seeds": seeds,
        "success_rate": success,
        "final_success_rate": final_success,
        "n_frames": n_frames,
        "elapsed_s": round(elapsed, 2),
        "frames_per_second": round(fps, 1),
        "versions": {"metaworld": _version("metaworld"), "mujoco": _version("mujoco"),
                     "torchrl": _version("torchrl"), "python": platform.python_version()},
    }
    write_trajectories(root, splits, source="metaworld", algebra="metaworld", info=info, overwrite=overwrite)
    if progress:
        print(f"MetaWorld: {n_frames} frames ({sum(len(v) for v in splits.values())} episodes) in "
              f"{elapsed:.1f}s = {fps:.1f} frames/s -> {root}")
        for split in splits:
            rates = ", ".join(f"{t} {r:.2f}" for t, r in success[split].items())
            print(f"  {split} success rate: {rates}")
    return root


def main(argv: Sequence[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m coco_rl.data.metaworld",
                                     description="Collect noisy-expert MetaWorld pixel trajectories.")
    parser.add_argument("--root", required=True, help="output folder")
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS), help="MetaWorld v3 task names")
    parser.add_argument("--episodes", type=int, default=10, help="train episodes per task")
    parser.add_argument("--test-episodes", type=int, default=2, help="test episodes per task")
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
    )


if __name__ == "__main__":
    main()

"""How MetaWorld's hand follows an action: the response to a one-step pulse, and a least-squares
fit of each step's hand move on the current and the two previous actions of a collection.

    MUJOCO_GL=egl python experiments/metaworld_lag.py --data data/metaworld_explore --repeats 1 4

The pulse: from a reset of ``--task``, action ``+1`` on x at step 1, zero otherwise; the hand's
x move per step (mm) for each action repeat. The fit: on the train split (steps 2 onward of
every episode), ``Δhand_t ≈ W0 a_t + W1 a_{t-1} + W2 a_{t-2} + b``; the diagonal of each
``W`` (mm of hand move per unit of action, x / y / z) says how much of a step's move the
current action explains.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from tensordict import TensorDict


def pulse(task: str, repeat: int, steps: int = 8) -> list[float]:
    from coco_rl.envs.metaworld import MetaWorldPixelEnv

    env = MetaWorldPixelEnv(task, action_repeat=repeat, max_steps=steps + 1, seed=0)
    try:
        td = env.reset()
        x = [float(td["state"][0])]
        for t in range(steps):
            a = torch.tensor([1.0 if t == 1 else 0.0, 0.0, 0.0, 0.0])
            td = env.step(TensorDict({"action": a}, []))["next"]
            x.append(float(td["state"][0]))
    finally:
        env.close()
    return (np.diff(x) * 1000).round(2).tolist()


def fit(root: str) -> np.ndarray:
    from coco_rl.data.trajectories import TrajectoryDataset

    d = TrajectoryDataset(root, "train").data
    a, move, step = d["action"].double(), (d["next", "state"][:, :3] - d["state"][:, :3]).double(), d["step"]
    keep = step[2:] > 1  # a_{t-1}, a_{t-2} in the same episode
    x = torch.cat([a[2:][keep, :3], a[1:-1][keep, :3], a[:-2][keep, :3], torch.ones(int(keep.sum()), 1,
                                                                                     dtype=torch.float64)], 1)
    w = torch.linalg.lstsq(x, move[2:][keep]).solution  # (10, 3)
    return np.array([[float(w[3 * lag + i, i]) * 1000 for i in range(3)] for lag in range(3)])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="button-press-topdown-wall")
    parser.add_argument("--repeats", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--data", default="", help="a MetaWorld collection to fit (optional)")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    for r in args.repeats:
        print(f"action repeat {r}: hand x move per step (mm) after a pulse at step 1: {pulse(args.task, r)}")
    if args.data:
        w = fit(args.data)
        for lag, name in enumerate(("a_t", "a_t-1", "a_t-2")):
            print(f"{name}: {' / '.join(f'{v:.1f}' for v in w[lag])} mm per unit (x / y / z), mean {w[lag].mean():.1f}")


if __name__ == "__main__":
    main()

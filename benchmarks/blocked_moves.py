"""Where Mini-SSMB models miss: each action's one-step prediction on the test states whose
cell ahead is blocked and on the free ones (issue 12: the planner exploits the blocked
forward move).

The biased behaviour policy walks forward only when the cell ahead is free, so a blocked
forward move (the agent stays put) is rare in the training stream. For every test state,
model and evaluated action this script imagines one greedy step and scores it against the
true branch frames of the three evaluated actions: ``right`` is the share of states whose
prediction is nearest (mean squared error) to the branch of the action taken, ``mse`` its
mean squared error to that branch (in uint8 units), both split by ``blocked``. It also
counts the training split's transitions by action and blockage.

    python benchmarks/blocked_moves.py --data data/mini_ssmb_small \\
        --checkpoints outputs/paired_study/equal_compute/seed0/baseline/checkpoint \\
                      outputs/paired_study/equal_compute/seed0/coco/checkpoint
"""

from __future__ import annotations

import argparse

import torch

from coco_rl.actions import get_algebra
from coco_rl.data import MiniSSMB
from coco_rl.models import load_checkpoint


def nearest_branch(pred: torch.Tensor, branches: torch.Tensor, action: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``pred [N, 3, H, W]``, ``branches [N, A, 3, H, W]`` (uint8 or float) -> whether each
    prediction is nearest to branch ``action`` (ties count as right only if ``action`` is the
    first of the nearest) and its mean squared error to that branch, both ``[N]``."""
    d = (pred.float()[:, None] - branches.float()).pow(2).flatten(2).mean(2)  # (N, A)
    return d.argmin(1) == action, d[:, action]


@torch.no_grad()
def measure(checkpoint: str, test: MiniSSMB, batch: int = 200) -> list[dict]:
    model = load_checkpoint(checkpoint).eval()
    alg = model.algebra
    px, blocked = test.data["pixels"][:], test.data["blocked"][:]
    branches = test.data["branches", "pixels"][:][:, list(alg.evaluated)]  # (N, 3, 3, H, W)
    rows = []
    for j, act in enumerate(alg.evaluated):
        onehot = torch.nn.functional.one_hot(torch.full((len(px), 1), act), alg.n).float()
        pred = torch.cat([model.imagine(px[i : i + batch, None], onehot[i : i + batch])["pixels"][:, 0]
                          for i in range(0, len(px), batch)])
        right, mse = nearest_branch(pred, branches, j)
        for name, mask in (("blocked", blocked), ("free", ~blocked)):
            rows.append({"checkpoint": checkpoint, "action": alg.names[act], "states": name, "n": int(mask.sum()),
                         "right": float(right[mask].float().mean()), "mse": float(mse[mask].mean())})
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a Mini-SSMB folder (its train and test splits)")
    parser.add_argument("--checkpoints", nargs="+", required=True)
    args = parser.parse_args(argv)
    train, test = MiniSSMB(args.data, "train"), MiniSSMB(args.data, "test")
    a, b = train.data["action"][:], train.data["blocked"][:]
    a = a.argmax(-1) if a.ndim > 1 else a
    names = get_algebra(train.algebra_name).names
    counts = ", ".join(f"{name} {int(((a == k) & b).sum())} / {int(((a == k) & ~b).sum())}" for k, name in enumerate(names))
    print(f"training transitions by action, blocked / free cell ahead: {counts} "
          f"(blocked states: {float(b.float().mean()):.1%})")
    print("| checkpoint | action | cell ahead | states | nearest branch right | mse to the true branch |")
    print("|---|---|---|---|---|---|")
    for ck in args.checkpoints:
        for r in measure(ck, test):
            print(f"| {r['checkpoint']} | {r['action']} | {r['states']} | {r['n']} | {r['right']:.3f} | {r['mse']:.1f} |")


if __name__ == "__main__":
    main()

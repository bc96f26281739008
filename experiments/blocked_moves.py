"""Where Mini-SSMB models miss: each action's one-step prediction on the test states whose
cell ahead is blocked and on the free ones (issue 12: the planner exploits the blocked
forward move).

The biased behaviour policy walks forward only when the cell ahead is free, so a blocked
forward move (the agent stays put) is rare in the training stream. For every test state,
model and evaluated action this script imagines one greedy step and scores it against the
true branch frames of the three evaluated actions: ``right`` is branch-form ARC's
correctness (:func:`coco_rl.metrics.arc_branch_correct`: the prediction nearest (MAE) to the
branch of the action taken; a tie of ``n`` nearest branches counts ``1/n``), ``mse`` its
mean squared error to that branch (in uint8 units), both split by ``blocked``, and by what
blocks the cell ahead (``wall`` or ``obstacle``). ``agent kept`` is the planner's view, the
branch evaluation's measure (:func:`coco_rl.metrics.agent.count_agents`): the share of
predictions that hold exactly one agent, read from the pixels by the renderer's colours. A
prediction that loses the agent fails it however near it is to a branch; the goal-image
planner exploits such predictions (an agent gone differs from the goal in one tile, not two).
It also counts the training split's transitions by action and blockage.

    python experiments/blocked_moves.py --data data/mini_ssmb_small \\
        --checkpoints outputs/study/equal_compute/seed0/baseline/checkpoint \\
                      outputs/study/equal_compute/seed0/coco/checkpoint

``--failures DIR`` also draws, per checkpoint, the first forward predictions that lose the
agent (columns: the state, the true next frame, the prediction) as ``DIR/<n>_forward_failures.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from coco_rl.actions import get_algebra
from coco_rl.data import MiniSSMB
from coco_rl.envs.minigrid import OBSTACLE, WALL
from coco_rl.envs.minigrid_state import cells_ahead
from coco_rl.metrics import arc_branch_correct
from coco_rl.metrics.agent import count_agents
from coco_rl.models import load_checkpoint
from coco_rl.viz import save_frame_grid


@torch.no_grad()
def measure(checkpoint: str, test: MiniSSMB, batch: int = 200, failures: str | None = None,
            max_failures: int = 8) -> list[dict]:
    model = load_checkpoint(checkpoint).eval()
    alg = model.algebra
    px, blocked = test.data["pixels"][:], test.data["blocked"][:]
    branches = test.data["branches", "pixels"][:][:, list(alg.evaluated)]  # (N, 3, 3, H, W)
    layout, here = test.data["state", "layout"][:], test.data["state", "agent_pos"][:]
    _, what = cells_ahead(layout, here, test.data["state", "agent_dir"][:])  # the code of the cell ahead
    groups = (("blocked", blocked), ("free", ~blocked), ("blocked: wall", blocked & (what == WALL)),
              ("blocked: obstacle", blocked & (what == OBSTACLE)))
    preds = []
    for act in alg.evaluated:
        onehot = torch.nn.functional.one_hot(torch.full((len(px), 1), act), alg.n).float()
        preds.append(torch.cat([model.imagine(px[i : i + batch, None], onehot[i : i + batch])["pixels"][:, 0]
                                for i in range(0, len(px), batch)]))
    correct, _ = arc_branch_correct(torch.stack(preds, 1), branches)  # (N, 3); no two Mini-SSMB branches coincide
    rows = []
    for j, (act, pred) in enumerate(zip(alg.evaluated, preds)):
        right = correct[:, j]
        mse = (pred.float() - branches[:, j].float()).pow(2).flatten(1).mean(1)  # (N,)
        kept = count_agents(pred) == 1
        if failures and alg.names[act] == "forward" and not bool(kept.all()):
            bad = (~kept).nonzero().flatten()[:max_failures]
            grid = torch.stack([px[bad], branches[bad, j], pred[bad].to(px.dtype)], 1)  # (rows, 3, 3, H, W)
            labels = [f"state {int(i)}{' (blocked)' if bool(blocked[i]) else ''}" for i in bad]
            name = Path(failures) / f"{_slug(checkpoint)}_forward_failures.png"
            save_frame_grid(grid, name, row_labels=labels, col_labels=["state", "true next", "predicted"],
                            title=f"forward: {int((~kept).sum())} of {len(kept)} predictions lose the agent")
            print(f"failures: {name}")
        for name, mask in groups:
            n = int(mask.sum())
            rows.append({"checkpoint": checkpoint, "action": alg.names[act], "states": name, "n": n,
                         "right": float(right[mask].mean()) if n else float("nan"),
                         "mse": float(mse[mask].mean()) if n else float("nan"),
                         "agent_kept": float(kept[mask].float().mean()) if n else float("nan")})
    return rows


def _slug(checkpoint: str) -> str:
    parts = [p for p in Path(checkpoint).parts if p not in ("checkpoint", "outputs")]
    return "_".join(parts[-3:]) or "model"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a Mini-SSMB folder (its train and test splits)")
    parser.add_argument("--checkpoints", nargs="+", required=True)
    parser.add_argument("--failures", default=None, metavar="DIR", help="draw the forward predictions that lose the agent")
    args = parser.parse_args(argv)
    train, test = MiniSSMB(args.data, "train"), MiniSSMB(args.data, "test")
    a, b = train.data["action"][:], train.data["blocked"][:]
    a = a.argmax(-1) if a.ndim > 1 else a
    names = get_algebra(train.algebra_name).names
    counts = ", ".join(f"{name} {int(((a == k) & b).sum())} / {int(((a == k) & ~b).sum())}" for k, name in enumerate(names))
    print(f"training transitions by action, blocked / free cell ahead: {counts} "
          f"(blocked states: {float(b.float().mean()):.1%})")
    print("| checkpoint | action | cell ahead | states | ARC (nearest branch right) | mse to the true branch | agent kept |")
    print("|---|---|---|---|---|---|---|")
    for ck in args.checkpoints:
        for r in measure(ck, test, failures=args.failures):
            print(f"| {r['checkpoint']} | {r['action']} | {r['states']} | {r['n']} | {r['right']:.3f} | {r['mse']:.1f} "
                  f"| {r['agent_kept']:.3f} |")


if __name__ == "__main__":
    main()

"""Controllability of the reference predictors on a Mini-SSMB test split.

    python benchmarks/reference_controllability.py                 # generates the paper-size test split
    python benchmarks/reference_controllability.py --root DATA     # an existing dataset
    python benchmarks/reference_controllability.py --root DATA --checkpoint CKPT  # + that tokenizer's ceiling

The simulator must score ARC 1 / DE 0 and keep the agent in every frame; copying the
current frame and returning the factual future for every action are the two ways of
ignoring the action. With ``--checkpoint`` the table adds the ceiling of that world
model's tokenizer: its reconstruction of the simulator's frames. Also writes
``--grid`` (default ``outputs/mini_ssmb_branches.png``): test states with their true
branch frames.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import torch

from coco_rl.data import MiniSSMB, make_mini_ssmb
from coco_rl.metrics import evaluate_controllability
from coco_rl.evaluation.references import SimulatorPredictor, TokenizerCeiling, action_blind_predictor, copy_predictor
from coco_rl.models import load_checkpoint
from coco_rl.viz import save_frame_grid

COLUMNS = ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "ARC_forward_free", "ARC_forward_blocked",
           "agent_kept_min", "DE", "DE_mse")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=None)
    parser.add_argument("--n-test", type=int, default=3_000)
    parser.add_argument("--grid", default="outputs/mini_ssmb_branches.png")
    parser.add_argument("--checkpoint", default=None, help="a world model whose tokenizer ceiling to add")
    args = parser.parse_args()
    tmp = None
    root = args.root
    if root is None:
        tmp = tempfile.mkdtemp(prefix="ssmb-ref-")
        root = make_mini_ssmb(Path(tmp) / "data", n_train=100, n_test=args.n_test, progress=False)
    try:
        test = MiniSSMB(root, "test")
        print(f"{len(test)} test states, blocked-forward fraction {test.stats['blocked_forward_fraction']:.3f}")
        widths = [max(13, len(c) + 2) for c in COLUMNS]
        print(f"{'predictor':<14}" + "".join(f"{c:>{w}}" for c, w in zip(COLUMNS, widths)) + f"{'time (s)':>10}")
        predictors = [("simulator", SimulatorPredictor()), ("copy-frame", copy_predictor),
                      ("action-blind", action_blind_predictor)]
        if args.checkpoint:
            model = load_checkpoint(args.checkpoint).eval()
            predictors.append(("tokenizer", TokenizerCeiling(model)))
        for name, predictor in predictors:
            start = time.perf_counter()
            table = evaluate_controllability(predictor, test, progress=False)
            elapsed = time.perf_counter() - start
            print(f"{name:<14}" + "".join(f"{table[c]:>{w}.4f}" for c, w in zip(COLUMNS, widths)) + f"{elapsed:>10.1f}")
        batch = test.branch_batch(torch.arange(0, 8 * 37, 37) % len(test))
        frames = torch.cat([batch["pixels"][:, None], batch["branches", "pixels"]], 1)
        names = ["s_t", *(f"next | {a}" for a in test.algebra.names)]
        path = save_frame_grid(frames, args.grid, col_labels=names, title="Mini-SSMB test states and branches")
        print(f"frame grid -> {path}")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

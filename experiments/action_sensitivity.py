"""Does a world model's one-step prediction use the action (issue 11, target 4)? Per
checkpoint, teacher-forced token cross-entropy on real transitions of a trajectory dataset
under the true, the batch-shuffled and the inverse actions, on all tokens and on the tokens
that change, and the reward head's MSE (:func:`coco_rl.evaluation.action_use.action_sensitivity`).

    python experiments/action_sensitivity.py --data data/metaworld_explore --splits train test \\
        --checkpoints baseline=outputs/paired_metaworld_local/metaworld_local_pix/seed0/baseline/checkpoint

Writes ``<out>/action_sensitivity.json`` and prints a table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.evaluation.action_use import action_sensitivity
from coco_rl.io import write_json
from coco_rl.models import load_checkpoint


def table(rows: list[dict]) -> str:
    lines = ["| model | split | changed tokens | CE true / shuffled / inverse (all tokens) | "
             "CE true / shuffled / inverse (changed tokens) | reward MSE (variance) |", "|---|---|---|---|---|---|"]
    for r in rows:
        ce = r["ce"]
        lines.append(f"| {r['label']} | {r['split']} | {r['changed_share']:.3f} | "
                     + " / ".join(f"{ce[k]['all']:.3f}" for k in ("true", "shuffled", "inverse")) + " | "
                     + " / ".join(f"{ce[k]['changed']:.3f}" for k in ("true", "shuffled", "inverse"))
                     + f" | {r['reward_mse']:.2f} ({r['reward_var']:.2f}) |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a trajectory dataset (e.g. a MetaWorld collection)")
    parser.add_argument("--splits", nargs="+", default=["test"])
    parser.add_argument("--checkpoints", nargs="+", required=True, metavar="LABEL=DIR")
    parser.add_argument("--transitions", type=int, default=256, help="random transitions per split (0: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--out", default="outputs/action_sensitivity")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for spec in args.checkpoints:
        label, sep, path = spec.partition("=")
        if not sep:
            raise SystemExit(f"--checkpoints takes LABEL=DIR, got {spec!r}")
        model = load_checkpoint(path)
        for split in args.splits:
            res = action_sensitivity(model, TrajectoryDataset(args.data, split), args.transitions, args.seed)
            rows.append({"label": label, "checkpoint": path, "split": split, **res})
    text = table(rows)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "action_sensitivity.json", {"data": args.data, "rows": rows})
    (out / "action_sensitivity.md").write_text(text + "\n")
    return rows


if __name__ == "__main__":
    main()

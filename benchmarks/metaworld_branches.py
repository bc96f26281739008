"""MetaWorld with counterfactual ground truth (issue 11, target 4): the true simulator's own
delta-form scores, and world models judged in branch form against the simulator's futures
under the factual, the inverse and the zero actions.

    MUJOCO_GL=egl python benchmarks/metaworld_branches.py --data data/metaworld_explore --max-clips 96 \\
        --checkpoints baseline=outputs/paired_metaworld_local/metaworld_local/seed0/baseline/checkpoint \\
                      coco=outputs/paired_metaworld_local/metaworld_local/seed0/coco/checkpoint

The branches (``coco_rl.evaluation.simulator_reference.simulator_branches``: every test
episode replayed from its recorded seed and actions, the MuJoCo state saved at each clip
start and restored after each branch) are computed once and cached in
``<out>/branches_<K>_<clips>.safetensors``; each checkpoint's scores go to
``<out>/scores.json`` (reused while the checkpoint's files are unchanged: their SHA-256 is
stored with the scores) and the table to ``<out>/table.md``.

An MBPO run directory (``recipes/mbpo_metaworld.py``'s ``out``, e.g. a cell of
``benchmarks/mbpo.py``) is taken as a checkpoint too: its latest saved world model is
exported to ``<run>/world_model`` first. Such a model knows one task: pass ``--tasks``
(and a collection recorded with the run's action repeat, e.g. ``data/metaworld_r2n01``)::

    MUJOCO_GL=egl python benchmarks/metaworld_branches.py --data data/metaworld_r2n01 --horizon 3 \
        --tasks button-press-topdown-wall --max-clips 0 --out outputs/metaworld_branches_mbpo \
        --checkpoints baseline=outputs/bench_mbpo_clip3/button-press-topdown-wall/mbpo-baseline/seed0

Paired over seeds: ``--compare coco=c0,c1,c2 baseline=b0,b1,b2`` (the labels given to
``--checkpoints``, the i-th of each list from the same seed) adds the mean paired difference
of each branch score with its 95% t-interval (``coco_rl.evaluation.stats.paired_difference``)
to the table and to ``scores.json`` under ``"compare"``, per readout: with ``--readout mean``
it pairs those labels' mean-readout rows.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

import torch

from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.evaluation.stats import format_difference, paired_difference
from coco_rl.evaluation.simulator_reference import (branch_form, branch_scores, load_branches, save_branches,
                                                    simulator_branches, simulator_reference)
from coco_rl.io import write_json
from coco_rl.models.checkpoint import load_checkpoint
from coco_rl.models.transformer import READOUTS
from coco_rl.rl.runner import export_world_model


def _fmt(x) -> str:
    return f"{x:+.3f}" if isinstance(x, float) else str(x)


def checkpoint_digest(folder: str | Path) -> str:
    """SHA-256 over a checkpoint folder's file names and contents: a checkpoint retrained in
    place gets new scores instead of its old ones."""
    folder = Path(folder)
    h = hashlib.sha256()
    for f in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(folder)).encode())
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a MetaWorld collection (coco_rl.data.metaworld)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-clips", type=int, default=96, help="clips, evenly spread (0: all)")
    parser.add_argument("--checkpoints", nargs="*", default=[], metavar="LABEL=DIR",
                        help="checkpoint folders or MBPO run directories")
    parser.add_argument("--tasks", nargs="+", default=None, help="only these tasks' clips (default: all)")
    parser.add_argument("--out", default="outputs/metaworld_branches")
    parser.add_argument("--readout", choices=READOUTS, default="argmax",
                        help="the models' greedy readout for these rollouts (mean: each FSQ digit's expectation, "
                             "rounded; WorldTransformer.set_readout); rows are labelled with it")
    parser.add_argument("--compare", nargs=2, default=None, metavar="NAME=L1,L2,...",
                        help="two lists of row labels paired in order (one per seed): their paired differences")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = TrajectoryDataset(args.data, args.split)
    tag = "" if args.tasks is None else "_" + "+".join(args.tasks)
    cache = out / f"branches_{args.horizon}_{args.max_clips or 'all'}{tag}.safetensors"
    if cache.is_file():
        branches, check = load_branches(cache)
        if check.get("root") != str(dataset.root) or check.get("split") != args.split:
            raise SystemExit(f"{cache} holds the branches of {check.get('root')}/{check.get('split')}, "
                             f"not {dataset.root}/{args.split}: pass another --out")
    else:
        branches, check = simulator_branches(dataset, horizon=args.horizon, max_clips=args.max_clips or None,
                                             tasks=args.tasks, progress=not args.quiet)
        save_branches(branches, check, cache)
    sim = simulator_reference(branches)
    own = branch_form(branches["branches"], branches["branches"])  # the simulator's rollouts are the branches
    print(f"{len(branches)} clips of {dataset.root}/{args.split}, K={args.horizon}; replay check: max |diff| "
          f"{check['replay_max_abs_diff']}, {check['replay_frames_differing']} start frames differ")
    scores_path = out / "scores.json"
    scores = json.loads(scores_path.read_text()) if scores_path.is_file() else {}
    scores["simulator"] = {"delta": sim, "branch": own}
    for spec in args.checkpoints:
        label, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"--checkpoints takes LABEL=DIR, got {spec!r}")
        if (Path(path) / "state" / "state.json").is_file():  # an MBPO run: its latest world model
            path = str(export_world_model(path))
        label = row_label(label, args.readout)
        key = f"{label}={path}"
        digest = checkpoint_digest(path) if Path(path).is_dir() else None
        if key not in scores or scores[key].get("sha256") != digest:
            model = load_checkpoint(path).eval()
            model.transformer.set_readout(args.readout)
            scores[key] = {"branch": branch_scores(model, branches, dataset, progress=not args.quiet),
                           "sha256": digest, "label": label, "path": path}
            write_json(scores_path, scores, indent=1)
    write_json(scores_path, scores, indent=1)
    lines = ["| predictor | delta ARC_ref | delta ARC_inv | DE | branch ARC (chance 1/3) | ref | inv | zero | "
             "per step k | tokenizer ceiling |", "|---|---|---|---|---|---|---|---|---|---|",
             f"| true simulator | {sim['ARC_ref']:.3f} | {sim['ARC_inv']:.3f} | {sim['DE']:.3f} | {own['ARC_branch']:.3f} | "
             f"{own['ARC_ref']:.3f} | {own['ARC_inv']:.3f} | {own['ARC_zero']:.3f} | "
             f"{' / '.join(f'{x:.2f}' for x in own['ARC_branch_k'])} | |"]
    for key, s in scores.items():
        if key in ("simulator", "compare"):
            continue
        b = s["branch"]
        label, path = (s["label"], s["path"]) if "label" in s else key.split("=", 1)  # older scores: no label
        lines.append(f"| {label} (`{path}`) | | | | {b['ARC_branch']:.3f} | {b['ARC_ref']:.3f} | "
                     f"{b['ARC_inv']:.3f} | {b['ARC_zero']:.3f} | {' / '.join(f'{x:.2f}' for x in b['ARC_branch_k'])} | "
                     f"{b['ceiling_ARC_branch']:.3f} |")
    if args.compare:
        c = compare(scores, *args.compare, readout=args.readout)
        scores["compare"] = {**scores.get("compare", {}), args.readout: c}
        write_json(scores_path, scores, indent=1)
        lines += ["", f"| {c['names'][0]} − {c['names'][1]}, paired over {c['n']} seeds, readout={args.readout} | "
                  "mean [95% t-interval] |",
                  "|---|---|"]
        lines += [f"| {key} | {format_difference(r)} |" for key, r in c["differences"].items()]
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print(f"simulator per step k: ARC_inv {' / '.join(f'{x:.3f}' for x in sim['ARC_inv_k'])}, "
          f"DE {' / '.join(f'{x:.3f}' for x in sim['DE_k'])}")
    print(table)
    return scores


BRANCH_KEYS = ("ARC_branch", "ARC_ref", "ARC_inv", "ARC_zero")


def row_label(label: str, readout: str) -> str:
    """A checkpoint's row label under ``readout`` (argmax rows keep the label as given)."""
    return label if readout == "argmax" else f"{label}, readout={readout}"


def compare(scores: dict, first: str, second: str, readout: str = "argmax") -> dict:
    """Paired differences ``first − second`` of the branch scores under ``readout``, e.g.
    ``first="coco=c0,c1"``, ``second="baseline=b0,b1"``: the i-th labels of the two lists
    were trained from one seed."""
    by_label = {s["label"]: s["branch"] for key, s in scores.items() if isinstance(s, dict) and "label" in s}
    names, columns = [], []
    for spec in (first, second):
        name, _, labels = spec.partition("=")
        labels = [x for x in labels.split(",") if x]
        if not name or not labels:
            raise SystemExit(f"--compare takes NAME=LABEL1,LABEL2,..., got {spec!r}")
        labels = [row_label(x, readout) for x in labels]
        missing = [x for x in labels if x not in by_label]
        if missing:
            raise SystemExit(f"--compare: no scored row labelled {missing} (scored: {sorted(by_label)})")
        names.append(name)
        columns.append([by_label[x] for x in labels])
    if len(columns[0]) != len(columns[1]):
        raise SystemExit(f"--compare pairs by seed: {len(columns[0])} labels against {len(columns[1])}")
    if len(columns[0]) < 2:
        raise SystemExit("--compare needs at least 2 seeds for an interval")
    return {"names": names, "n": len(columns[0]),
            "differences": {k: paired_difference([b[k] for b in columns[0]], [b[k] for b in columns[1]])
                            for k in BRANCH_KEYS}}


if __name__ == "__main__":
    main()

"""How stable a tokenizer's tokens are from one frame to the next, and what it leaves of
delta-form ARC_ref (issue 11, MetaWorld): per tokenizer (or world-model) checkpoint, on the
test split of a trajectory dataset, the share of tokens that change from ``s_t`` to
``s_{t+1}``, overall and binned by the largest pixel change of their patch
(:func:`coco_rl.evaluation.delta.token_stability`), and the oracle ceiling
(:func:`coco_rl.evaluation.delta.tokenizer_ceiling`).

    python experiments/token_stability.py --data data/metaworld_explore \\
        --checkpoints outputs/paired_metaworld_explore/tokenizer outputs/paired_metaworld_local/tokenizer
"""

from __future__ import annotations

import argparse
import json

import torch

from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.evaluation.delta import STABILITY_BINS, token_stability, tokenizer_ceiling
from coco_rl.models import load_checkpoint


@torch.no_grad()
def measure(checkpoint: str, data: str, horizon: int = 4, max_clips: int = 300, transitions: int = 128,
            stride: int = 7) -> dict:
    model = load_checkpoint(checkpoint).eval()
    test = TrajectoryDataset(data, "test")
    tok = model.config.tokenizer
    about = {"checkpoint": checkpoint, "grid": tok.grid, "encoder_norm": tok.encoder_norm, "encoder_kernel": tok.encoder_kernel}
    return {**about, **token_stability(model.tokenizer, test, max_transitions=transitions, stride=stride),
            **tokenizer_ceiling(model.tokenizer, test, horizon=horizon, max_clips=max_clips)}


def table(rows: list[dict]) -> str:
    bins = [f"[{lo}, {hi})" for lo, hi in STABILITY_BINS]
    lines = ["| checkpoint | encoder | changed | " + " | ".join(f"changed, patch Δ {b}" for b in bins)
             + " | ARC_ref ceiling | from D(E(s_t)) | PSNR |",
             "|---|---|---|" + "---|" * len(bins) + "---|---|---|"]
    for r in rows:
        cells = [f"{r['bins'][b]['changed']:.3f} ({r['bins'][b]['share']:.0%} of patches)" for b in bins]
        lines.append(f"| {r['checkpoint']} | {r['encoder_norm']} norm, {r['encoder_kernel']}x{r['encoder_kernel']} | "
                     f"{r['changed']:.3f} | " + " | ".join(cells)
                     + f" | {r['ARC_ref_ceiling']:.3f} | {r['ARC_ref_ceiling_recon']:.3f} | {r['PSNR_tokenizer']:.2f} dB |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True, help="tokenizer or world-model checkpoints")
    parser.add_argument("--data", required=True, help="a trajectory dataset folder (its test split)")
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-clips", type=int, default=300)
    parser.add_argument("--transitions", type=int, default=128, help="test transitions for the stability")
    parser.add_argument("--stride", type=int, default=7, help="every stride-th test transition")
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv)
    rows = [measure(ck, args.data, args.horizon, args.max_clips, args.transitions, args.stride) for ck in args.checkpoints]
    print(table(rows))
    for r in rows:
        if "fsq_steps" in r:
            f = r["fsq_steps"]
            print(f"{r['checkpoint']}: of the changed tokens, {f['one_level_one_digit']:.1%} move one FSQ level in one "
                  f"digit, {f['at_most_one_level_per_digit']:.1%} at most one level in every digit; "
                  f"{f['digits_changed']:.2f} digits change on average")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return rows


if __name__ == "__main__":
    main()

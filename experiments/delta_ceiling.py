"""What the tokenizer leaves of delta-form ARC on a trajectory dataset (issue 11, MetaWorld).

Delta-form ARC (``METRICS.md``) compares the predicted change ``ŝ_{t+k} - s_t`` with the
true one ``s_{t+k} - s_t``, ``s_t`` being the *real* frame. A world model predicts decoded
token frames, so every prediction carries the tokenizer's reconstruction error, and when
the arm moves a few pixels per step that error can outweigh the change itself. This
script measures, on the test split, per checkpoint:

* ``ARC_ref ceiling``: delta-form ARC_ref of the tokenizer oracle ``D(E(s_{t+k}))`` (the
  true future through the tokenizer): no world model can score above it with this
  tokenizer;
* ``ARC_ref``, ``ARC_inv`` of the model's greedy rollouts, as the recipe reports them;
* the same two with the change measured from the *reconstructed* current frame
  ``D(E(s_t))`` instead of ``s_t`` (``*_recon``): the reconstruction error common to both
  frames cancels, so these say whether the model moves the scene the way the actions
  say. A diagnostic beside the metric, not a replacement for it.

    python experiments/delta_ceiling.py --checkpoints outputs/paired_metaworld/metaworld/seed0/*/checkpoint \\
        --data data/metaworld --horizon 4
"""

from __future__ import annotations

import argparse
import json

import torch

from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.evaluation.delta import WorldModelRollout, clip_batch, tokenizer_ceiling
from coco_rl.frames import to_uint8
from coco_rl.metrics import arc_delta
from coco_rl.models import load_checkpoint


@torch.no_grad()
def measure(checkpoint: str, data: str, horizon: int, max_clips: int, batch: int) -> dict:
    model = load_checkpoint(checkpoint).eval()
    test = TrajectoryDataset(data, "test")
    c = model.config.context_frames
    clips = test.clips(c - 1 + horizon)[:max_clips]
    rollout = WorldModelRollout(model)
    alg = model.algebra
    parts = {k: [] for k in ("current", "future", "ref", "inv", "recon")}
    for i in range(0, len(clips), batch):
        b = clip_batch(test, clips[i : i + batch], c)
        ctx = rollout.prepare_context(b["context"])
        actions = b["actions"].to(torch.float32)
        parts["current"].append(b["current"])
        parts["future"].append(b["future"])
        parts["recon"].append(to_uint8(model.decode(model.encode(b["current"]))))
        parts["ref"].append(rollout(ctx, actions))
        parts["inv"].append(rollout(ctx, alg.inverse_action(actions)[0]))  # per-step inverses, in order
    f = {k: torch.cat(v).float() / 255 for k, v in parts.items()}
    model_arc = arc_delta(f["current"], f["future"], f["ref"], f["inv"])
    # the change measured from D(E(s_t)): shift every prediction by s_t - D(E(s_t))
    shift = (f["current"] - f["recon"])[:, None]
    recon = arc_delta(f["current"], f["future"], f["ref"] + shift, f["inv"] + shift)
    # the oracle over the split's K-step clips (the model's own clips when it has one context frame)
    ceiling = tokenizer_ceiling(model, test, horizon, max_clips, batch)
    return {
        "checkpoint": checkpoint, "clips": len(clips), "horizon": horizon,
        "ARC_ref_ceiling": ceiling["ARC_ref_ceiling"], "ARC_ref_ceiling_recon": ceiling["ARC_ref_ceiling_recon"],
        "ARC_ref": float(model_arc["arc_ref"]), "ARC_inv": float(model_arc["arc_inv"]),
        "ARC_ref_recon": float(recon["arc_ref"]), "ARC_inv_recon": float(recon["arc_inv"]),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True)
    parser.add_argument("--data", required=True, help="a trajectory dataset folder (its test split)")
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-clips", type=int, default=300)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv)
    rows = [measure(ck, args.data, args.horizon, args.max_clips, args.batch) for ck in args.checkpoints]
    keys = ("ARC_ref_ceiling", "ARC_ref", "ARC_inv", "ARC_ref_ceiling_recon", "ARC_ref_recon", "ARC_inv_recon")
    print("| checkpoint | clips | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for r in rows:
        print(f"| {r['checkpoint']} | {r['clips']} | " + " | ".join(f"{r[k]:+.3f}" for k in keys) + " |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()

"""Why a blocked forward move loses the agent: the two slots that can change, read one by one.

On a Mini-SSMB test state whose cell ahead is blocked, the true next frame under
``forward`` is the current one. Each token slot is one 8x8 tile, so exactly two slots can
matter: the agent's cell ``a`` and the cell ahead ``b``. This script runs each checkpoint's
greedy one-step prediction under ``forward`` on every blocked test state (and, for
comparison, on the free ones) and counts, against the tokenizer's code of the true frame:

* ``a wrong``, ``b wrong``: the slot does not hold the true frame's code (blocked: the agent
  left its cell; something arrived ahead);
* ``one wrong``: exactly one of the two is wrong, so the two slots told two different
  stories (blocked, ``a`` wrong: the agent left and arrived nowhere; free, ``b`` wrong: the
  same) -- the independent-slot reading of the failure;
* ``p(a)``, ``p(b)``: the trunk's mean probabilities of the true codes, and ``p(a) p(b)`` the
  mean of their product, the consistent outcome's probability under independent slots.

With a refiner (``model.transformer.refine_layers > 0``) every row is given twice: for the
trunk's own picks (``trunk``) and for the model's decoding (``refined``). A token-decoding
checkpoint decodes a frame token by token (each slot conditioned on the ones before it in
raster order).

    python experiments/frame_consistency.py --data data/mini_ssmb_small --split val \\
        --checkpoints outputs/refine/checkpoint outputs/token/checkpoint
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch

from coco_rl.data import MiniSSMB
from coco_rl.io import write_json
from coco_rl.envs.minigrid_state import cells_ahead
from coco_rl.models import load_checkpoint

GRID = 8  # Mini-SSMB's 64x64 frames are 8x8 tiles of 8 px, one token slot each


@torch.no_grad()
def slot_reading(checkpoint: str, split: MiniSSMB, batch: int = 250) -> list[dict]:
    """One row per (cell ahead ``blocked`` / ``free``, decoding) with the shares of the module docstring."""
    model = load_checkpoint(checkpoint).eval()
    tf = model.transformer
    alg = model.algebra
    fwd = alg.names.index("forward")
    d = split.data
    layout, pos, direction = d["state", "layout"][:], d["state", "agent_pos"][:], d["state", "agent_dir"][:]
    ahead, _ = cells_ahead(layout, pos, direction)
    slot_a = pos[:, 1] * GRID + pos[:, 0]  # (S,)
    slot_b = ahead[:, 1].clamp(0, GRID - 1) * GRID + ahead[:, 0].clamp(0, GRID - 1)
    decodings = ["trunk", "refined"] if tf.refiner is not None else [tf.decoding]
    tally = {(g, p): torch.zeros(7) for g in ("blocked", "free") for p in decodings}
    for start in range(0, len(split), batch):
        idx = torch.arange(start, min(start + batch, len(split)))
        b = split.branch_batch(idx, model.config.context_frames)
        ctx = model.encode(b["context", "pixels"])  # (n, C, N)
        true = model.encode(b["branches", "pixels"][:, fwd])  # (n, N)
        act = torch.nn.functional.one_hot(torch.full((len(idx), 1), fwd), alg.n)
        drafts, probs = _drafts(model, ctx, act)
        rows = torch.arange(len(idx))
        a, bb = slot_a[idx], slot_b[idx]
        p_a = probs[rows, a, true[rows, a]]
        p_b = probs[rows, bb, true[rows, bb]]
        for p, tok in zip(decodings, drafts):
            wrong_a = tok[rows, a] != true[rows, a]
            wrong_b = tok[rows, bb] != true[rows, bb]
            vals = torch.stack([torch.ones(len(idx)), wrong_a.float(), wrong_b.float(), (wrong_a ^ wrong_b).float(),
                                p_a, p_b, p_a * p_b], 1)
            blocked = d["blocked"][idx]
            tally["blocked", p] += vals[blocked].sum(0)
            tally["free", p] += vals[~blocked].sum(0)
    out = []
    for (group, p), v in tally.items():
        n = float(v[0])
        out.append({"checkpoint": checkpoint, "states": group, "decoding": p, "n": int(n),
                    "a_wrong": float(v[1] / n), "b_wrong": float(v[2] / n), "one_wrong": float(v[3] / n),
                    "p_a": float(v[4] / n), "p_b": float(v[5] / n), "p_ab": float(v[6] / n)})
    return out


def _drafts(model, ctx: torch.Tensor, act: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The model's greedy frame, preceded by the trunk's own picks for a model with a
    refiner, and the trunk's slot probabilities ``[n, N, V]`` (teacher-forced on the model's
    frame; under token decoding those of its own greedy frame, slot by slot)."""
    tf = model.transformer
    tokens = model.imagine(ctx, act, decode=False)["tokens"][:, 0]  # the model's own decoding
    logits = tf(ctx, act, tokens[:, None])["logits"][:, 0]  # a frame's slots depend only on earlier frames
    probs = logits.float().softmax(-1)
    return ([tokens] if tf.refiner is None else [logits.argmax(-1), tokens]), probs


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a Mini-SSMB folder")
    parser.add_argument("--split", default="val", choices=["val", "test"])
    parser.add_argument("--checkpoints", nargs="+", required=True)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows, the command and the commit here")
    args = parser.parse_args(argv)
    split = MiniSSMB(args.data, args.split)
    rows = [r for ck in args.checkpoints for r in slot_reading(ck, split)]
    print("| checkpoint | cell ahead | decoding | states | a wrong | b wrong | one wrong | p(a) | p(b) | p(a) p(b) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['checkpoint']} | {r['states']} | {r['decoding']} | {r['n']} | {r['a_wrong']:.3f} | {r['b_wrong']:.3f} "
              f"| {r['one_wrong']:.3f} | {r['p_a']:.3f} | {r['p_b']:.3f} | {r['p_ab']:.3f} |")
    if args.json:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
        from provenance import git_commit, machine

        command = "python experiments/frame_consistency.py " + shlex.join(sys.argv[1:] if argv is None else argv)
        write_json(args.json, {"command": command, "commit": git_commit(), "machine": machine(), "rows": rows})


if __name__ == "__main__":
    main()

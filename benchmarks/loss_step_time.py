"""Training-step time of the CoCo objectives relative to the cross-entropy baseline.

    python benchmarks/loss_step_time.py                 # tiny preset, Mini-SSMB clips, CPU
    python benchmarks/loss_step_time.py --size small --device cuda --batch 16

Same model, same batches, same process: a full step (loss, backward, AdamW) for
``baseline``, ``msc2``, ``asc2`` and ``coco``, best-of-``repeats`` median over ``steps``
steps each, interleaved so that machine noise hits every loss alike. The target is CoCo
at most 1.6x the baseline. ``--cf-fractions`` adds CoCo runs whose counterfactual branches
cover only that share of each batch (``cf_fraction``; the reference loss keeps the whole
batch).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from coco_rl.data import MiniSSMB, make_mini_ssmb
from coco_rl.models import CoCoWorldModel, WorldModelConfig
from coco_rl.objectives import make_loss

LOSSES = ("baseline", "msc2", "asc2", "coco")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=1)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cf-fractions", type=float, nargs="*", default=[0.5, 0.25])
    args = parser.parse_args()
    device = torch.device(args.device)
    root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=2000, n_test=10, progress=False)
    train = MiniSSMB(root, "train")
    rb = train.replay_buffer(batch_size=args.batch, slice_len=args.horizon)
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset(args.size, horizon=args.horizon), device=device)
    for p in model.tokenizer.parameters():
        p.requires_grad_(False)
    # pre-tokenized batches, as the training recipe feeds them
    batches = []
    for _ in range(args.steps):
        b = rb.sample()
        frames = torch.cat([b["pixels"], b["next", "pixels"][:, -1:]], 1).to(device)
        tok, mtok = model.encode(frames), model.encode(frames.flip(-1))
        b = b.exclude("pixels", ("next", "pixels")).to(device)
        b["tokens"], b["next", "tokens"] = tok[:, :-1], tok[:, 1:]
        b["mirror_tokens"], b["next", "mirror_tokens"] = mtok[:, :-1], mtok[:, 1:]
        batches.append(b)
    losses = {name: make_loss(name, model, args.horizon) for name in LOSSES}
    for f in args.cf_fractions:
        losses[f"coco@{f:g}"] = make_loss("coco", model, args.horizon, cf_fraction=f)
    # the variant the controllability study recommends: no cycle term (zero + mirror only)
    losses["coco-nocyc"] = make_loss("coco", model, args.horizon, lambda_cyc=0.0)
    for f in args.cf_fractions:
        losses[f"coco-nocyc@{f:g}"] = make_loss("coco", model, args.horizon, lambda_cyc=0.0, cf_fraction=f)
    names = list(losses)
    opt = torch.optim.AdamW(model.transformer.parameters(), lr=1e-4)

    def step(loss_fn, batch):
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        return out

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    for name in names:  # warm-up
        step(losses[name], batches[0])
    times = {name: [] for name in names}
    valid = []
    for _ in range(args.repeats):
        for name in names:
            per = []
            for batch in batches:
                sync()
                start = time.perf_counter()
                out = step(losses[name], batch)
                sync()
                per.append(time.perf_counter() - start)
                if name == "msc2":
                    valid.append(float(out["cycle_valid_fraction"]))
            times[name].append(statistics.median(per))
    base = min(times["baseline"])
    print(f"preset {args.size}, device {args.device}, batch {args.batch}, K={args.horizon}; "
          f"invertible share of sequences {statistics.mean(valid):.2f}")
    print(f"{'loss':<16}{'step (ms)':>12}{'vs baseline':>14}")
    for name in names:
        t = min(times[name])
        print(f"{name:<16}{t * 1e3:>12.1f}{t / base:>13.2f}x")


if __name__ == "__main__":
    main()

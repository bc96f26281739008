"""Training-step time of the CoCo objectives relative to the cross-entropy baseline.

    python benchmarks/loss_step_time.py                 # tiny preset, Mini-SSMB clips, CPU
    python benchmarks/loss_step_time.py --size small --device cuda --batch 16 --repeats 15

Same model, same pre-tokenized batches, same process. One *step* is the main job's
transformer step (:func:`coco_rl.training.trainer.world_model_updater`, a
:class:`~coco_rl.optim.WorldModelUpdater` with ``TrainConfig.cpu()``'s optimiser settings):
the loss forward (for MSC2/CoCo including the greedy reference rollout of the cycle term),
backward, the gradient clipping and the AdamW update; tokenization is excluded (the recipe
tokenizes the stream once). Each *repeat* runs one block of ``--steps`` steps per
loss, the blocks of all losses back to back in an order rotated from repeat to repeat, so
that slow phases of a shared machine hit every loss alike; a block's figure is the median
of its step times. The ratio of a loss is taken within each repeat (its block median over
the baseline's block median of the same repeat), and the table reports the median of these
per-repeat ratios with their min-max spread over the repeats. A wide spread means the
machine was not quiet enough for the ratio to be trusted; add repeats.

The target (the issue's) is full CoCo (``coco``: all terms on the whole batch) at most
1.6x the baseline. The other rows are variants and are labelled as such: ``coco@f``
gives the counterfactual branches only the share ``f`` of each batch (``cf_fraction``),
``coco-nocyc`` drops the cycle term (``lambda_cyc=0``), which is then no longer the
objective the paper specifies; ``main job`` is the objective ``recipes/train_worldmodel.py``
trains by default (``TrainConfig.cpu()``), whatever it is.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from coco_rl.data import MiniSSMB, make_mini_ssmb
from coco_rl.models import CoCoWorldModel, WorldModelConfig
from coco_rl.objectives import LossConfig, make_loss
from coco_rl.training import TrainConfig
from coco_rl.training.trainer import world_model_updater

LOSSES = ("baseline", "msc2", "asc2", "coco")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=1)
    parser.add_argument("--steps", type=int, default=10, help="steps per block (one block per loss and repeat)")
    parser.add_argument("--repeats", type=int, default=7, help="interleaved repeats; the ratios are per-repeat medians")
    parser.add_argument("--cf-fractions", type=float, nargs="*", default=[0.5, 0.25])
    parser.add_argument("--states", type=int, default=2000, help="Mini-SSMB training states the clips come from")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=args.states, n_test=10, progress=False)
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
    losses = {name: make_loss(LossConfig(kind=name), model, args.horizon) for name in LOSSES}
    for f in args.cf_fractions:
        losses[f"coco@{f:g}"] = make_loss(LossConfig(cf_fraction=f), model, args.horizon)
    # the variant the controllability study recommends: no cycle term (zero + mirror only)
    losses["coco-nocyc"] = make_loss(LossConfig(lambda_cyc=0.0), model, args.horizon)
    for f in args.cf_fractions:
        losses[f"coco-nocyc@{f:g}"] = make_loss(LossConfig(lambda_cyc=0.0, cf_fraction=f), model, args.horizon)
    # the main job's own objective (TrainConfig.cpu(): its loss, weights, cf_fraction, cycle options)
    main_job = TrainConfig.cpu()
    losses["main job"] = make_loss(main_job.loss, model, args.horizon)
    names = list(losses)
    # one updater per loss, each the main job's step (its own AdamW state on the shared model)
    updaters = {name: world_model_updater(main_job, model, loss_fn) for name, loss_fn in losses.items()}

    def step(name, batch):
        return updaters[name].update(batch)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    for name in names:  # warm-up: allocator, kernels, AdamW state
        for batch in batches[:2]:
            step(name, batch)
    block = {name: [] for name in names}  # block medians, one per repeat
    valid = []
    for r in range(args.repeats):
        for name in names[r % len(names):] + names[: r % len(names)]:
            per = []
            for batch in batches:
                sync()
                start = time.perf_counter()
                out = step(name, batch)
                sync()
                per.append(time.perf_counter() - start)
                if name == "msc2":
                    valid.append(float(out["cycle_valid_fraction"]))
            block[name].append(statistics.median(per))
    print(report(args, names, block, valid))


def report(args, names, block, valid) -> str:
    """The table, with what each column measures."""
    lines = [
        f"preset {args.size}, device {args.device}, threads {torch.get_num_threads()}, batch {args.batch}, K={args.horizon}, "
        f"{args.repeats} interleaved repeats of {args.steps} steps per loss; "
        f"invertible share of sequences {statistics.mean(valid):.2f}",
        "step (ms): median over repeats of the block median of one training step (loss forward incl. the",
        "  cycle's greedy rollout, backward, gradient clipping, AdamW; batches pre-tokenized)",
        "ratio: median over repeats of (block median / baseline block median of the same repeat);",
        "  spread: min-max of those per-repeat ratios",
        f"{'loss':<18}{'step (ms)':>11}{'ratio':>9}{'spread':>16}",
    ]
    for name in names:
        ratios = [t / base for t, base in zip(block[name], block["baseline"])]
        lines.append(f"{name:<18}{statistics.median(block[name]) * 1e3:>11.1f}{statistics.median(ratios):>8.2f}x"
                     f"{f'[{min(ratios):.2f}, {max(ratios):.2f}]':>16}")
    ratios = [t / base for t, base in zip(block["coco"], block["baseline"])]
    verdict = "met" if max(ratios) <= 1.6 else ("not met" if min(ratios) > 1.6 else "undecided (the spread straddles 1.6)")
    lines.append(f"target (full coco <= 1.6x baseline, in every repeat): {verdict}; "
                 f"coco ratio {statistics.median(ratios):.2f}x [{min(ratios):.2f}, {max(ratios):.2f}]")
    return "\n".join(lines)


if __name__ == "__main__":
    main()

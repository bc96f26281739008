"""Where an MBPO run's world-model time goes: one transformer update, one tokenizer update and
one imagination round, for several ``clip_horizon`` settings, side by side in one process.

    python experiments/mbpo_update_cost.py                         # the cpu preset, clips 10 and 3
    python experiments/mbpo_update_cost.py --clip-horizons 0 5 3 2 --world-model coco --repeats 5

The learners share one real storage of random 64x64 episodes (the timings do not depend on
the pixels) and the ``cpu`` preset's schedule (``MBPOConfig.cpu()``: the tiny model, batch
8 clips); ``clip_horizon=0`` is the preset itself (clips of ``horizon`` = 10 transitions).
Each repeat times ``--updates`` transformer updates, as many tokenizer updates and one
imagination round (``rollouts`` x ``horizon`` steps under a DrQ-v2 policy) per setting,
the settings in an order rotated from repeat to repeat, so that a busy machine slows every
setting alike; the table gives the median over repeats of each block's mean, and the
transformer update's ratio to the first setting's within each repeat (median, min-max).

It also prints what a 30k-frame run of the cpu schedule spends on them: updates every
``transformer_every`` / ``tokenizer_every`` frames after the seed frames, plus the
pretraining updates, and one imagination round every ``rollout_every`` frames.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torchrl.data import Bounded

from coco_rl.cli import set_options
from coco_rl.rl import DrQV2Agent, DrQV2Config, MBPOConfig, WorldModelLearner
from coco_rl.rl.mbpo import IMAGINED_KEYS
from coco_rl.rl.replay import EpisodeWriter, make_storage, toy_episode


def random_episodes(episodes: int, steps: int, size: int = 64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    td = toy_episode(steps, batch=episodes, size=size)
    td["pixels"] = torch.randint(0, 256, td["pixels"].shape, generator=g, dtype=torch.uint8)
    td["next", "pixels"] = torch.randint(0, 256, td["next", "pixels"].shape, generator=g, dtype=torch.uint8)
    return td


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip-horizons", type=int, nargs="+", default=[0, 3])
    parser.add_argument("--world-model", choices=["baseline", "coco"], default="baseline")
    parser.add_argument("--updates", type=int, default=5, help="updates of each kind per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--frames", type=int, default=30_000, help="run length for the projected totals")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    base = MBPOConfig.cpu()
    real = make_storage(2_000)
    EpisodeWriter(real).add_episodes(random_episodes(4, 100))
    spec = Bounded(-1.0, 1.0, (4,))
    agent = DrQV2Agent(spec, (3, 64, 64), DrQV2Config.cpu(), seed=0)
    learners = {}
    for k in args.clip_horizons:
        cfg = set_options(base, {"loss.kind": args.world_model, "clip_horizon": k})
        learners[k] = WorldModelLearner(real, cfg, frame_stack=3, seed=0)
    times = {k: {"transformer": [], "tokenizer": [], "imagine": []} for k in learners}
    ratios = {k: [] for k in learners}
    keys = list(learners)
    for r in range(args.repeats):
        order = keys[r % len(keys):] + keys[: r % len(keys)]
        this = {}
        for k in order:
            m = learners[k]
            t0 = time.perf_counter()
            for _ in range(args.updates):
                m.update_transformer()
            times[k]["transformer"].append((time.perf_counter() - t0) / args.updates)
            t0 = time.perf_counter()
            for _ in range(args.updates):
                m.update_tokenizer()
            times[k]["tokenizer"].append((time.perf_counter() - t0) / args.updates)
            t0 = time.perf_counter()
            m.imagine(agent.policy, EpisodeWriter(make_storage(1_000), keys=IMAGINED_KEYS))
            times[k]["imagine"].append(time.perf_counter() - t0)
            this[k] = times[k]["transformer"][-1]
        for k in keys:
            ratios[k].append(this[k] / this[keys[0]])
    seed_frames = DrQV2Config.cpu().seed_frames
    after = args.frames - seed_frames
    print(f"MBPO world-model costs, cpu preset ({args.world_model}), {args.threads} thread(s), "
          f"{args.repeats} repeats x {args.updates} updates; projected for {args.frames:,} frames")
    print("| clip_horizon | clip frames | s / transformer update | vs first | s / tokenizer update "
          "| s / imagination round | projected transformer + tokenizer + imagination (min) |")
    print("|---|---|---|---|---|---|---|")
    for k in keys:
        cfg = learners[k].config
        med = {part: statistics.median(v) for part, v in times[k].items()}
        n_tr = cfg.pretrain_updates + after // cfg.transformer_every
        n_tok = cfg.pretrain_updates + after // cfg.tokenizer_every
        n_im = 1 + after // cfg.rollout_every
        total = (n_tr * med["transformer"] + n_tok * med["tokenizer"] + n_im * med["imagine"]) / 60
        rs = ratios[k]
        print(f"| {k or f'0 (= horizon {cfg.horizon})'} | {cfg.window} "
              f"| {med['transformer']:.3f} | {statistics.median(rs):.2f} [{min(rs):.2f}, {max(rs):.2f}] "
              f"| {med['tokenizer']:.3f} | {med['imagine']:.2f} | {total:.1f} |")


if __name__ == "__main__":
    main()

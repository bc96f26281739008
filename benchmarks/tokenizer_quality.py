"""Tokenizer quality on Mini-SSMB or a trajectory dataset: held-out PSNR / SSIM and codebook
usage after a short CPU training run (and, on trajectories, the delta-form ARC ceiling).

    python benchmarks/tokenizer_quality.py                    # tiny tokenizer, 1000 steps
    python benchmarks/tokenizer_quality.py --steps 3000 --size default
    python benchmarks/tokenizer_quality.py --root data/metaworld --steps 2000 --grid-side 16

On a trajectory dataset (MetaWorld, ...) it also reports what the tokenizer leaves of
delta-form ARC_ref (:func:`coco_rl.evaluation.delta.tokenizer_ceiling`): a world model on
this tokenizer cannot score above ``ARC_ref ceiling``. ``--grid-side``, ``--channels``,
``--res-blocks``, ``--pixel-channels`` and ``--levels`` override the size preset.

Trains with the recipe's tokenizer step (:class:`~coco_rl.optim.TokenizerUpdater`: AdamW,
warm-up + cosine, MSE + 0.1 L1 + the worst-tile term; ``--tile-weight 0`` for the plain
pixel loss) on the training frames (:func:`~coco_rl.training.trainer.tokenizer_frames`:
every state and each episode's final frame, as the recipe) and reports, on held-out test
frames (the same selection), PSNR and SSIM of the reconstruction, the codes used and their
perplexity, and the wall time. Writes ``--grid`` with test frames and their reconstructions.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import tempfile
import time

import torch
from tqdm.auto import tqdm

from coco_rl.data import MiniSSMB, make_mini_ssmb, open_dataset
from coco_rl.evaluation.delta import tokenizer_ceiling
from coco_rl.io import write_json
from coco_rl.frames import to_uint8
from coco_rl.metrics.video import psnr, ssim
from coco_rl.models import TokenizerConfig, VideoTokenizer
from coco_rl.objectives import TokenizerLoss
from coco_rl.optim import TokenizerUpdater, warmup_cosine
from coco_rl.training.trainer import tokenizer_frames
from coco_rl.viz import save_frame_grid


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=None, help="an existing Mini-SSMB (default: generate 6000/1000 states)")
    parser.add_argument("--size", choices=["tiny", "default"], default="tiny")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--tile-weight", type=float, default=1.0, help="worst-tile term weight (0: plain pixel loss)")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid", default="outputs/tokenizer_reconstructions.png")
    parser.add_argument("--grid-side", type=int, default=0, help="token grid side (0: the preset's 8)")
    parser.add_argument("--channels", type=int, default=0)
    parser.add_argument("--res-blocks", type=int, default=0)
    parser.add_argument("--pixel-channels", type=int, default=0)
    parser.add_argument("--levels", type=int, nargs="+", default=None, help="FSQ levels (vocabulary: their product)")
    parser.add_argument("--horizon", type=int, default=4, help="trajectories: steps of the delta-form ceiling")
    parser.add_argument("--json", default="", help="also write the figures here")
    parser.add_argument("--split", default="test", choices=["test", "val"],
                        help="held-out split scored: test (reported figures) or val (choosing tokenizer settings)")
    args = parser.parse_args(argv)
    root = args.root or make_mini_ssmb(tempfile.mkdtemp() + "/d", 6000, 1000, progress=False)
    train, test = open_dataset(root, "train"), open_dataset(root, args.split, needed_by=f"--split {args.split}")
    torch.manual_seed(args.seed)
    config = TokenizerConfig.tiny() if args.size == "tiny" else TokenizerConfig()
    overrides = {"grid": args.grid_side, "channels": args.channels, "res_blocks": args.res_blocks,
                 "pixel_channels": args.pixel_channels, "levels": tuple(args.levels or ())}
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v})
    tok = VideoTokenizer(config)
    schedule = functools.partial(warmup_cosine, total=args.steps, peak=args.lr, warmup=args.warmup)
    updater = TokenizerUpdater(TokenizerLoss(tok, tile_weight=args.tile_weight), lr=args.lr, schedule=schedule)
    frames = tokenizer_frames(train.data)
    start = time.perf_counter()
    for _ in tqdm(range(args.steps), desc="tokenizer"):
        updater.update_frames(frames, args.batch)  # the global generator, seeded above
    seconds = time.perf_counter() - start
    tok.eval()
    truth = tokenizer_frames(test.data)
    with torch.no_grad():
        tokens = torch.cat([tok.encode(truth[i : i + 256]) for i in range(0, len(truth), 256)])
        recon = torch.cat([to_uint8(tok.decode(tokens[i : i + 256])) for i in range(0, len(tokens), 256)])
    usage = tok.codebook_usage(tokens)
    params = sum(p.numel() for p in tok.parameters())
    figures = {"root": str(root), "config": dataclasses.asdict(config), "steps": args.steps, "seconds": seconds,
               "threads": torch.get_num_threads(), "params": params, "held_out_frames": len(truth), "PSNR": float(psnr(recon, truth).mean()),
               "SSIM": float(ssim(recon, truth).mean()), "codes_used": int(usage["codes_used"])}
    print(f"tokenizer {args.size} ({params / 1e6:.2f} M parameters), {args.steps} steps of {args.batch} frames in {seconds:.0f}s "
          f"({torch.get_num_threads()} threads)")
    print(f"held-out frames        {len(truth)}")
    print(f"PSNR (dB)              {figures['PSNR']:.2f}")
    print(f"SSIM                   {figures['SSIM']:.4f}")
    print(f"codes used             {usage['codes_used']} / {tok.vocab_size} (perplexity {usage['perplexity']:.1f})")
    print(f"exact frames           {float((recon == truth).flatten(1).all(-1).double().mean()):.3f}")
    if isinstance(test, MiniSSMB):
        state = test.data["state"][:]
        at = state["agent_pos"][:, 1] * tok.config.grid + state["agent_pos"][:, 0]
        agent = tokens[torch.arange(len(at)), at]  # the states' frames come first
        per_dir = [torch.unique(agent[state["agent_dir"] == d]).tolist()[:6] for d in range(4)]
        print(f"agent-tile codes by direction (E, S, W, N): {per_dir}")
    else:
        ceiling = tokenizer_ceiling(tok, test, horizon=args.horizon)
        figures.update(ceiling)
        print(f"delta ARC_ref ceiling  {ceiling['ARC_ref_ceiling']:+.3f} over {ceiling['clips']} clips x "
              f"{args.horizon} steps (from D(E(s_t)): {ceiling['ARC_ref_ceiling_recon']:+.3f})")
    if args.json:
        write_json(args.json, figures)
    pick = torch.arange(0, 8) * (len(truth) // 8)
    save_frame_grid(torch.stack([truth[pick], recon[pick]], 0), args.grid, row_labels=["truth", "recon"])
    print(f"grid -> {args.grid}")
    return figures


if __name__ == "__main__":
    main()

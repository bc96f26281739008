"""Tokenizer quality on Mini-SSMB: held-out PSNR / SSIM and codebook usage after a short
CPU training run.

    python benchmarks/tokenizer_quality.py                    # tiny tokenizer, 1200 steps
    python benchmarks/tokenizer_quality.py --steps 3000 --size default

Trains like the recipe's tokenizer phase (AdamW, warm-up + cosine, MSE + 0.1 L1 + the
worst-tile term; ``--tile-weight 0`` for the plain pixel loss) on the
training frames and reports, on held-out test frames, PSNR and SSIM of the
reconstruction, the codes used and their perplexity, and the wall time. Writes
``--grid`` with test frames and their reconstructions.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from tensordict import TensorDict

from coco_rl.data import MiniSSMB, make_mini_ssmb
from coco_rl.frames import to_uint8
from coco_rl.metrics.video import psnr, ssim
from coco_rl.models import TokenizerConfig, VideoTokenizer
from coco_rl.objectives import TokenizerLoss
from coco_rl.training.trainer import _lr
from coco_rl.viz import save_frame_grid


def main() -> None:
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
    args = parser.parse_args()
    root = args.root or make_mini_ssmb(tempfile.mkdtemp() + "/d", 6000, 1000, progress=False)
    train, test = MiniSSMB(root, "train"), MiniSSMB(root, "test")
    torch.manual_seed(args.seed)
    tok = VideoTokenizer(TokenizerConfig.tiny() if args.size == "tiny" else TokenizerConfig())
    loss_fn = TokenizerLoss(tok, tile_weight=args.tile_weight)
    opt = torch.optim.AdamW(tok.parameters(), lr=args.lr, weight_decay=0.0)
    frames = train.data["pixels"].contiguous()
    start = time.perf_counter()
    for step in range(args.steps):
        for g in opt.param_groups:
            g["lr"] = _lr(step, args.steps, args.lr, args.warmup)
        idx = torch.randint(0, len(frames), (args.batch,))
        out = loss_fn(TensorDict(pixels=frames[idx], batch_size=[args.batch]))
        opt.zero_grad(set_to_none=True)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    seconds = time.perf_counter() - start
    tok.eval()
    truth = test.data["pixels"][:]
    with torch.no_grad():
        tokens = tok.encode(truth)
        recon = to_uint8(tok.decode(tokens))
    usage = tok.codebook_usage(tokens)
    params = sum(p.numel() for p in tok.parameters())
    print(f"tokenizer {args.size} ({params / 1e6:.2f} M parameters), {args.steps} steps of {args.batch} frames in {seconds:.0f}s "
          f"({torch.get_num_threads()} threads)")
    print(f"held-out frames        {len(truth)}")
    print(f"PSNR (dB)              {psnr(recon, truth).mean():.2f}")
    print(f"SSIM                   {ssim(recon, truth).mean():.4f}")
    print(f"codes used             {usage['codes_used']} / {tok.vocab_size} (perplexity {usage['perplexity']:.1f})")
    print(f"exact frames           {float((recon == truth).flatten(1).all(-1).double().mean()):.3f}")
    state = test.data["state"][:]
    at = state["agent_pos"][:, 1] * tok.config.grid + state["agent_pos"][:, 0]
    agent = tokens[torch.arange(len(tokens)), at]
    per_dir = [torch.unique(agent[state["agent_dir"] == d]).tolist()[:6] for d in range(4)]
    print(f"agent-tile codes by direction (E, S, W, N): {per_dir}")
    pick = torch.arange(0, 8) * (len(truth) // 8)
    save_frame_grid(torch.stack([truth[pick], recon[pick]], 0), args.grid, row_labels=["truth", "recon"])
    print(f"grid -> {args.grid}")


if __name__ == "__main__":
    main()

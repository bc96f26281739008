"""Imagination throughput: cross-frame KV cache vs re-encoding the prefix every frame.

    python benchmarks/imagination_throughput.py                       # tiny preset, CPU
    python benchmarks/imagination_throughput.py --size ivideogpt --device cuda

For batch 1, 64 and 256 and horizon 10 it measures frames/s of

* ``imagine``: ``cache="full"`` (one KV cache across frames, this library) against
  ``cache="frame"`` (the whole prefix re-encoded before each frame, cached only within the
  frame: what iVideoGPT's generation does);
* ``CoCoWorldModelEnv`` rollouts with ``use_cache=True`` against ``use_cache=False``
  (every step recomputes from the token window), decoding pixels each step.

Same model, same inputs, same process for each pair; the ratio is printed beside them.
Each configuration runs in a fresh subprocess so that its peak memory (max RSS on CPU,
``max_memory_allocated`` on CUDA) is its own.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

MODES = {"imagine": ("full", "frame"), "env": ("cache", "nocache")}


def run_one(args) -> dict:
    import resource

    import torch

    from coco_rl.envs import CoCoWorldModelEnv
    from coco_rl.models import CoCoWorldModel, WorldModelConfig

    torch.manual_seed(0)
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = CoCoWorldModel(WorldModelConfig.preset(args.size, horizon=args.horizon), device=device).eval()
    b, h = args.batch, args.horizon
    frames = torch.randint(0, 256, (b, 1, 3, 64, 64), dtype=torch.uint8, device=device)
    actions = torch.nn.functional.one_hot(torch.randint(0, 4, (b, h), device=device), 4)

    def once():
        if args.what == "imagine":
            model.imagine(frames, actions, cache=args.mode)
        else:
            env = CoCoWorldModelEnv(model, use_cache=args.mode == "cache", terminate=False)
            td = env.reset(env.context(frames))
            for k in range(h):
                td["action"] = actions[:, k]
                td = env.step_mdp(env.step(td))

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    with torch.no_grad():
        once()  # warm-up
        sync()
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            once()
            sync()
            times.append(time.perf_counter() - start)
    best = min(times)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"frames_per_s": b * h / best, "seconds": best, "peak_mb": peak,
            "params_m": sum(p.numel() for p in model.transformer.parameters()) / 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--what", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.what:  # child process: one configuration
        print(json.dumps(run_one(args)))
        return
    print(f"preset {args.size}, device {args.device}, horizon {args.horizon}, best of {args.repeats}")
    print(f"{'what':<8}{'batch':>6}{'cached f/s':>14}{'re-encode f/s':>15}{'ratio':>8}{'peak MB cached':>16}{'peak MB re-enc':>16}")
    for what, (fast, slow) in MODES.items():
        for batch in args.batches:
            res = {}
            for mode in (fast, slow):
                cmd = [sys.executable, __file__, "--size", args.size, "--device", args.device, "--horizon",
                       str(args.horizon), "--repeats", str(args.repeats), "--threads", str(args.threads),
                       "--what", what, "--mode", mode, "--batch", str(batch)]
                out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
                res[mode] = json.loads(out.strip().splitlines()[-1])
            a, b = res[fast], res[slow]
            print(f"{what:<8}{batch:>6}{a['frames_per_s']:>14.1f}{b['frames_per_s']:>15.1f}"
                  f"{a['frames_per_s'] / b['frames_per_s']:>7.2f}x{a['peak_mb']:>16.0f}{b['peak_mb']:>16.0f}", flush=True)
    print(f"transformer parameters: {res[fast]['params_m']:.2f} M")


if __name__ == "__main__":
    main()

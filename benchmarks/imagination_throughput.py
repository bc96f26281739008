"""Imagination throughput: ours against iVideoGPT's generation scheme, and the KV cache.

    python benchmarks/imagination_throughput.py --size tiny             # CPU
    python benchmarks/imagination_throughput.py --size small
    python benchmarks/imagination_throughput.py --size ivideogpt --device cuda --json out.json

For batch 1, 64 and 256 and horizon 10 it measures frames/s of

* imagination of token ids, top-k sampling (k = 100, temperature 1) after one context frame:
  ``WorldTransformer.generate`` with ``cache="full"`` (one KV cache across frames: ours) and
  ``cache="frame"`` (the whole prefix re-encoded before each frame, cached only within it),
  and the peer (``peer_ivideogpt.IVideoGPTPeer``): a Hugging Face ``LlamaForCausalLM`` with
  the same layers, width, heads, vocabulary and tokens per frame, generating frame by frame
  with ``generate(inputs_embeds=prefix)`` (iVideoGPT's scheme). ``ours/peer`` is the ratio
  of the first to the last. Needs ``transformers`` (``pip install -e ".[bench]"``);
  ``--no-peer`` skips it;
* the same token imagination with ``--decoding token`` (today's token-by-token model, same
  sizes and tokens per frame): ``ours/token`` is the gain of frame decoding alone;
* ``CoCoWorldModel.imagine`` on pixels (encode, imagine with ``cache="full"``, decode), same
  sampling: an extra column;
* ``CoCoWorldModelEnv`` rollouts with ``use_cache=True`` against ``use_cache=False``
  (every step recomputes from the token window), decoding pixels each step.

Each configuration runs in a fresh subprocess (so that its peak memory, max RSS on CPU or
``max_memory_allocated`` on CUDA, is its own) with the same ``--threads``; best of
``--repeats`` after one warm-up. ``--json PATH`` writes every row. ``--autocast bf16`` runs
every child under bf16 autocast (a GPU); ``benchmarks/gpu_imagination.sh`` is the prepared
GPU run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ENV_MODES = ("cache", "nocache")
TOKEN_MODES = ("full", "frame")


def build(args):
    """The model the child times, its inputs, and one call of the timed work."""
    import torch

    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.models.transformer import WorldTransformer

    device = torch.device(args.device)
    config = set_options(WorldModelConfig.preset(args.size, horizon=args.horizon), {"transformer.decoding": args.decoding})
    tf = config.transformer
    if args.tokens_per_frame:  # smoke tests only: token rows at a smaller frame
        if args.what not in ("tokens", "peer"):
            raise ValueError("--tokens-per-frame applies to the token rows only")
        tf = dataclasses.replace(tf, tokens_per_frame=args.tokens_per_frame)
    b, h, n = args.batch, args.horizon, tf.tokens_per_frame
    sample = {"temperature": args.temperature, "top_k": args.top_k}
    ctx = torch.randint(0, tf.vocab_size, (b, 1, n), device=device)
    actions = torch.nn.functional.one_hot(torch.randint(0, tf.action_dim, (b, h), device=device), tf.action_dim)

    if args.what == "peer":
        from peer_ivideogpt import IVideoGPTPeer  # a sibling script: sys.path[0] is this folder

        net = IVideoGPTPeer(tf, tf.action_dim).to(device).eval()
        return net, lambda: net.imagine(ctx, actions, **sample)
    if args.what == "tokens":
        net = WorldTransformer(tf).to(device).eval()
        return net, lambda: net.generate(ctx, actions, cache=args.mode, **sample)

    from coco_rl.envs import CoCoWorldModelEnv

    model = CoCoWorldModel(config, device=device).eval()
    frames = torch.randint(0, 256, (b, 1, 3, 64, 64), dtype=torch.uint8, device=device)
    if args.what == "imagine":
        return model.transformer, lambda: model.imagine(frames, actions, cache=args.mode, **sample)

    def rollout():
        env = CoCoWorldModelEnv(model, use_cache=args.mode == "cache", terminate=False)
        td = env.reset(env.context(frames))
        for k in range(h):
            td["action"] = actions[:, k]
            td = env.step_mdp(env.step(td))

    return model.transformer, rollout


def run_one(args) -> dict:
    import resource

    import torch

    torch.manual_seed(0)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    net, once = build(args)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if args.autocast == "bf16" else contextlib.nullcontext()
    with torch.no_grad(), autocast:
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
    return {"frames_per_s": args.batch * args.horizon / best, "seconds": best, "peak_mb": peak,
            "params_m": sum(p.numel() for p in net.parameters()) / 1e6, "threads": torch.get_num_threads()}


def child(args, what: str, mode: str | None, batch: int, decoding: str | None = None) -> dict:
    cmd = [sys.executable, __file__, "--size", args.size, "--device", args.device, "--horizon", str(args.horizon),
           "--repeats", str(args.repeats), "--threads", str(args.threads), "--top-k", str(args.top_k),
           "--temperature", str(args.temperature), "--what", what, "--batch", str(batch),
           "--decoding", decoding or args.decoding, "--autocast", args.autocast]
    if mode:
        cmd += ["--mode", mode]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=0, help="torch threads in every child (0: torch's default)")
    parser.add_argument("--top-k", type=int, default=100)
    parser.add_argument("--temperature", type=float, default=1.0)
    parser.add_argument("--decoding", default="frame", choices=["frame", "token"],
                        help="our layout (the token-decoded model is timed beside it as 'token dec.')")
    parser.add_argument("--autocast", default="none", choices=["none", "bf16"], help="bf16 autocast (GPU)")
    parser.add_argument("--peer", action=argparse.BooleanOptionalAction, default=None,
                        help="time the iVideoGPT peer (default: on when transformers imports)")
    parser.add_argument("--env", action=argparse.BooleanOptionalAction, default=True, help="the env rollout rows")
    parser.add_argument("--json", type=Path, default=None, help="write every row here")
    parser.add_argument("--what", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--tokens-per-frame", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.what:  # child process: one configuration
        print(json.dumps(run_one(args)))
        return
    if args.peer is None:
        args.peer = importlib.util.find_spec("transformers") is not None
    elif args.peer:
        from peer_ivideogpt import import_transformers

        import_transformers()  # the error names the bench extra

    print(f"preset {args.size}, device {args.device}, horizon {args.horizon}, top-k {args.top_k}, "
          f"temperature {args.temperature}, threads {args.threads or 'default'}, best of {args.repeats}")
    rows = []
    token_column = args.decoding == "frame"
    print(f"{'imagine':<8}{'batch':>6}{'ours f/s':>11}{'re-enc f/s':>12}{'full/frame':>12}{'peer f/s':>10}"
          f"{'ours/peer':>11}" + (f"{'token dec. f/s':>16}{'ours/token':>12}" if token_column else "")
          + f"{'pixels f/s':>12}{'peak MB ours/peer':>19}")
    for batch in args.batches:
        full, frame = (child(args, "tokens", m, batch) for m in TOKEN_MODES)
        # today's token-by-token model, same sizes and tokens per frame: the gain of frame decoding alone
        token = child(args, "tokens", "full", batch, decoding="token") if token_column else None
        peer = child(args, "peer", None, batch) if args.peer else None
        pixels = child(args, "imagine", "full", batch)
        row = {"what": "imagine", "batch": batch, "ours": full, "reencode": frame, "token_decoding": token, "peer": peer,
               "pixels": pixels, "ours_over_reencode": full["frames_per_s"] / frame["frames_per_s"],
               "ours_over_peer": full["frames_per_s"] / peer["frames_per_s"] if peer else None,
               "ours_over_token": full["frames_per_s"] / token["frames_per_s"] if token else None}
        rows.append(row)
        p = f"{peer['frames_per_s']:>10.1f}{row['ours_over_peer']:>10.2f}x" if peer else f"{'-':>10}{'-':>11}"
        t = f"{token['frames_per_s']:>16.1f}{row['ours_over_token']:>11.2f}x" if token else ""
        pm = f"{full['peak_mb']:.0f} / {peer['peak_mb']:.0f}" if peer else f"{full['peak_mb']:.0f} / -"
        print(f"{'':<8}{batch:>6}{full['frames_per_s']:>11.1f}{frame['frames_per_s']:>12.1f}"
              f"{row['ours_over_reencode']:>11.2f}x{p}{t}{pixels['frames_per_s']:>12.1f}{pm:>19}", flush=True)
    print(f"transformer parameters: ours {full['params_m']:.2f} M"
          + (f", peer {peer['params_m']:.2f} M (Llama's gated MLP: three matrices)" if peer else ""))
    if args.env:
        print(f"{'env':<8}{'batch':>6}{'cached f/s':>14}{'re-encode f/s':>15}{'ratio':>8}{'peak MB cached':>16}{'peak MB re-enc':>16}")
        for batch in args.batches:
            a, b = (child(args, "env", m, batch) for m in ENV_MODES)
            rows.append({"what": "env", "batch": batch, "cache": a, "nocache": b,
                         "cache_over_nocache": a["frames_per_s"] / b["frames_per_s"]})
            print(f"{'':<8}{batch:>6}{a['frames_per_s']:>14.1f}{b['frames_per_s']:>15.1f}"
                  f"{a['frames_per_s'] / b['frames_per_s']:>7.2f}x{a['peak_mb']:>16.0f}{b['peak_mb']:>16.0f}", flush=True)
    if args.json:
        import torch

        meta = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                if k not in ("what", "mode", "batch", "tokens_per_frame")}
        versions = {"python": platform.python_version(), "torch": torch.__version__}
        if args.peer:
            import transformers

            versions["transformers"] = transformers.__version__
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": meta, "versions": versions, "machine": platform.machine(),
                                         "rows": rows}, indent=2) + "\n")
        print(f"rows written to {args.json}")


if __name__ == "__main__":
    main()

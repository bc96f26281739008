"""Imagination throughput: ours against iVideoGPT's generation scheme, and the KV cache.

    python benchmarks/imagination_throughput.py --size tiny             # CPU, record in benchmarks/results/imagination/
    python benchmarks/imagination_throughput.py --size small --batches 1 64 --no-env
    python benchmarks/imagination_throughput.py --size ivideogpt --device cuda --autocast bf16

For each batch (1, 64, 256) and horizon 10 it measures frames/s of token imagination, top-k
sampling (k = 100, temperature 1) after one context frame, by

* **ours**: frame decoding (every token of a frame in one pass) with one KV cache across
  frames, ``generate(cache="full")``;
* **re-encode**: the same model re-encoding the whole prefix before each frame
  (``cache="frame"``): ``ours/re-encode`` is the gain of the cross-frame cache;
* **token dec.**: this library's token-by-token model (``decoding="token"``, same sizes and
  tokens per frame) with its cross-frame KV cache;
* **peer**: iVideoGPT's scheme (``peer_ivideogpt.IVideoGPTPeer``): a Hugging Face
  ``LlamaForCausalLM`` with the same layers, width, heads, vocabulary and tokens per frame, its
  MLP sized to our MLP's multiply-adds, generating each frame token by token with
  ``generate(inputs_embeds=prefix)`` (the whole prefix re-encoded for every frame). Needs
  ``transformers`` (``pip install -e ".[bench]"``); ``--no-peer`` skips it.

What the ratios compare: ``ours/peer`` changes the factorisation (a frame per pass against a
token per pass) *and* the cache; ``token/peer`` keeps the factorisation (both token by token)
and measures the cache and the implementation alone. Both models use our tokenizer's
``tokens_per_frame`` (64 at every preset); iVideoGPT itself predicts a future frame as 16
tokens (its tokenizer conditions them on the context frames' tokens), so at its own 16 tokens
the peer would do a quarter of the passes per frame. Two more columns: ``CoCoWorldModel.imagine``
on pixels (encode, imagine with ``cache="full"``, decode) and ``CoCoWorldModelEnv`` rollouts with
``use_cache=True`` against ``False``, decoding pixels each step.

Each configuration runs in a fresh subprocess (so that its peak memory, max RSS on CPU or
``max_memory_allocated`` on CUDA, is its own) with the same ``--threads``: one warm-up, then
``--repeats`` timed calls, summarised as min / median / max. A ratio is the ratio of the
medians; its range pairs the extremes (fastest over slowest, slowest over fastest), since the
two processes' repeats are not paired. The record (``--json``, by default
``benchmarks/results/imagination/<size>_<device>[_bf16].json``) holds the command, the commit,
the machine, the repeats and every row; ``benchmarks/report.py`` renders the README's rows
from it. Run it on an otherwise idle machine: a shared one times its neighbours.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "benchmarks" / "results" / "imagination"
ENV_MODES = ("cache", "nocache")
TOKEN_MODES = ("full", "frame")
# iVideoGPT's future frames: 16 tokens each (its paper, the compressive tokenizer's dynamics tokens)
IVIDEOGPT_FUTURE_TOKENS = 16


def build(args):
    """The model the child times, its inputs, and one call of the timed work."""
    import torch

    from coco_rl.cli import set_options
    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.models.transformer import make_transformer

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
        net = make_transformer(tf).to(device).eval()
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


def spread(values) -> dict:
    """``{"min", "median", "max"}`` of ``values``.

    Examples:
        >>> spread([3.0, 1.0, 2.0])
        {'min': 1.0, 'median': 2.0, 'max': 3.0}
    """
    values = list(values)
    if not values:
        raise ValueError("spread needs at least one value")
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def ratio(a: dict, b: dict) -> dict:
    """``a / b`` of two children's frames/s: the medians' ratio, its range from the extremes.

    Examples:
        >>> ratio({"frames_per_s": {"min": 8.0, "median": 10.0, "max": 12.0}},
        ...       {"frames_per_s": {"min": 1.0, "median": 2.0, "max": 4.0}})
        {'min': 2.0, 'median': 5.0, 'max': 12.0}
    """
    x, y = a["frames_per_s"], b["frames_per_s"]
    return {"min": x["min"] / y["max"], "median": x["median"] / y["median"], "max": x["max"] / y["min"]}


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
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    frames = args.batch * args.horizon
    return {"frames_per_s": spread(frames / t for t in times), "seconds": times, "peak_mb": peak,
            "params_m": sum(p.numel() for p in net.parameters()) / 1e6, "threads": torch.get_num_threads()}


def child(args, what: str, mode: str | None, batch: int, decoding: str = "frame") -> dict:
    cmd = [sys.executable, __file__, "--size", args.size, "--device", args.device, "--horizon", str(args.horizon),
           "--repeats", str(args.repeats), "--threads", str(args.threads), "--top-k", str(args.top_k),
           "--temperature", str(args.temperature), "--what", what, "--batch", str(batch),
           "--decoding", decoding, "--autocast", args.autocast]
    if mode:
        cmd += ["--mode", mode]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _fps(c: dict | None) -> str:
    return f"{c['frames_per_s']['median']:.1f}" if c else "-"


def _x(r: dict | None) -> str:
    return f"{r['median']:.2f}x [{r['min']:.2f}, {r['max']:.2f}]" if r else "-"


def imagine_row(args, batch: int) -> dict:
    """Every token-imagination configuration at ``batch`` and their ratios."""
    full, frame = (child(args, "tokens", m, batch) for m in TOKEN_MODES)
    token = child(args, "tokens", "full", batch, decoding="token")
    peer = child(args, "peer", None, batch) if args.peer else None
    pixels = child(args, "imagine", "full", batch)
    ratios = {"ours_over_reencode": ratio(full, frame), "ours_over_token": ratio(full, token),
              "ours_over_peer": ratio(full, peer) if peer else None,
              "token_over_peer": ratio(token, peer) if peer else None}
    return {"what": "imagine", "batch": batch, "ours": full, "reencode": frame, "token_decoding": token,
            "peer": peer, "pixels": pixels, "ratios": ratios}


def write_record(path: Path, record: dict) -> None:
    """Write whole, then rename: a reader never sees half a record."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, path)


def parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per configuration (min / median / max)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads in every child (0: torch's default)")
    parser.add_argument("--top-k", type=int, default=100)
    parser.add_argument("--temperature", type=float, default=1.0)
    parser.add_argument("--autocast", default="none", choices=["none", "bf16"], help="bf16 autocast (GPU)")
    parser.add_argument("--peer", action=argparse.BooleanOptionalAction, default=None,
                        help="time the iVideoGPT peer (default: on when transformers imports)")
    parser.add_argument("--env", action=argparse.BooleanOptionalAction, default=True, help="the env rollout rows")
    parser.add_argument("--json", type=Path, default=None,
                        help="the record (default: benchmarks/results/imagination/<size>_<device>[_bf16].json)")
    parser.add_argument("--what", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--decoding", default="frame", choices=["frame", "token"], help=argparse.SUPPRESS)
    parser.add_argument("--tokens-per-frame", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    return args


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(argv)
    if args.what:  # child process: one configuration
        print(json.dumps(run_one(args)))
        return
    if args.peer is None:
        args.peer = importlib.util.find_spec("transformers") is not None
    elif args.peer:
        from peer_ivideogpt import import_transformers

        import_transformers()  # the error names the bench extra
    path = args.json or RECORDS / f"{args.size}_{args.device.replace(':', '')}{'_bf16' if args.autocast == 'bf16' else ''}.json"

    print(f"preset {args.size}, device {args.device}, horizon {args.horizon}, top-k {args.top_k}, "
          f"temperature {args.temperature}, threads {args.threads or 'default'}, {args.repeats} repeats "
          "(frames/s: median; ratios: median [min, max])")
    print(f"{'batch':>6}{'ours':>9}{'re-enc':>9}{'token dec.':>12}{'peer':>8}{'pixels':>9}"
          f"{'ours/peer':>24}{'token/peer':>24}{'ours/token':>24}{'ours/re-enc':>24}")
    rows = []
    for batch in args.batches:
        row = imagine_row(args, batch)
        rows.append(row)
        r = row["ratios"]
        print(f"{batch:>6}{_fps(row['ours']):>9}{_fps(row['reencode']):>9}{_fps(row['token_decoding']):>12}"
              f"{_fps(row['peer']):>8}{_fps(row['pixels']):>9}{_x(r['ours_over_peer']):>24}"
              f"{_x(r['token_over_peer']):>24}{_x(r['ours_over_token']):>24}{_x(r['ours_over_reencode']):>24}", flush=True)
    tpf = _tokens_per_frame(args)
    print(f"ours/peer: frame decoding against token decoding, plus the cache; token/peer: one factorisation "
          f"(token by token): the cache and the implementation. Both at {tpf} tokens per frame; iVideoGPT's future frames have "
          f"{IVIDEOGPT_FUTURE_TOKENS}.")
    print(f"transformer parameters: ours {rows[0]['ours']['params_m']:.2f} M"
          + (f", peer {rows[0]['peer']['params_m']:.2f} M (MLP matched in multiply-adds)" if args.peer else ""))
    if args.env:
        print(f"{'env':<6}{'cached f/s':>12}{'no cache f/s':>14}{'cache / no cache':>26}")
        for batch in args.batches:
            a, b = (child(args, "env", m, batch) for m in ENV_MODES)
            rows.append({"what": "env", "batch": batch, "cache": a, "nocache": b,
                         "ratios": {"cache_over_nocache": ratio(a, b)}})
            print(f"{batch:<6}{_fps(a):>12}{_fps(b):>14}{_x(rows[-1]['ratios']['cache_over_nocache']):>26}", flush=True)
    write_record(path, _record(args, argv, rows, tpf))
    print(f"record written to {path}")


def _tokens_per_frame(args) -> int:
    from coco_rl.models import WorldModelConfig

    return WorldModelConfig.preset(args.size, horizon=args.horizon).transformer.tokens_per_frame


def _record(args, argv, rows, tokens_per_frame: int) -> dict:
    import torch

    versions = {"python": platform.python_version(), "torch": torch.__version__}
    if args.peer:
        import transformers

        versions["transformers"] = transformers.__version__
    options = {k: v for k, v in vars(args).items() if k not in ("what", "mode", "batch", "decoding", "tokens_per_frame")}
    options["json"] = str(options["json"]) if options["json"] else None
    from provenance import git_commit, machine  # a sibling script: sys.path[0] is this folder

    return {"command": shlex.join(["python", "benchmarks/imagination_throughput.py", *argv]), "commit": git_commit(),
            "machine": machine(args.device), "repeats": args.repeats, "args": options, "versions": versions,
            "peer_tokens_per_frame": tokens_per_frame, "ivideogpt_future_tokens": IVIDEOGPT_FUTURE_TOKENS,
            "rows": rows}


if __name__ == "__main__":
    main()

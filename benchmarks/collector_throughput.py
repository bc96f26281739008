"""MetaWorld environment throughput through TorchRL ``Collector``s with 1, 2 and 4 workers.

    python benchmarks/collector_throughput.py --workers 1 2 4        # uniform random actions
    python benchmarks/collector_throughput.py --with-policy          # acting with the DrQ-v2 policy

Times ``num_collectors`` = 1, 2, 4 (processes on this machine; uniform random actions unless
``--with-policy``, which acts with the DrQ-v2 policy of the preset) for ``--steps`` agent
steps after a warm-up batch and reports agent steps and simulator frames per second, as
``recipes/mbpo_metaworld.py`` collects them; writes ``<out>/throughput.json``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

from coco_rl.io import write_json


def throughput(args) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch
    from torchrl.collectors import Collector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    from coco_rl.rl.config import parse_overrides
    from coco_rl.rl.env import metaworld_env_fn

    torch.set_num_threads(args.threads)
    cfg = parse_overrides([f"preset={args.preset}", f"task={args.task}", *args.set])
    env_fn = metaworld_env_fn(cfg.task, action_repeat=cfg.action_repeat, episode_steps=cfg.episode_steps,
                              frame_stack=cfg.agent.frame_stack, image_size=cfg.image_size)
    policy = None
    if args.with_policy:
        from coco_rl.rl import DrQV2Agent

        probe = env_fn()
        policy = DrQV2Agent(probe.action_spec, (3, cfg.image_size, cfg.image_size), cfg.agent).policy
        probe.close()
    rows = [_time_collector(Collector, SharedMemWeightSyncScheme, env_fn, policy, w, cfg, args.steps)
            for w in args.workers]
    return {"task": cfg.task, "policy": "DrQ-v2" if args.with_policy else "uniform random", "threads": args.threads,
            "cpu_count": os.cpu_count(), "collect_steps": cfg.collect_steps, "rows": rows}


def _time_collector(collector_cls, sync_scheme, env_fn, policy, workers: int, cfg, steps_asked: int) -> dict:
    """Agent steps per second of one collector of ``workers`` processes, after its first (warm-up) batch."""
    fpb = workers * cfg.collect_steps
    total = math.ceil(steps_asked / fpb) * fpb + fpb  # the first batch is the warm-up
    kwargs = dict(frames_per_batch=fpb, total_frames=total, auto_register_policy_transforms=False)
    if workers > 1:
        kwargs.update(num_collectors=workers, sync=True)
        if policy is not None:  # as the recipe syncs its policy; a random policy has no weights
            kwargs["weight_sync_schemes"] = {"policy": sync_scheme(atomic=True)}
    t0 = time.perf_counter()
    collector = collector_cls(env_fn, policy, **kwargs)
    steps, start, setup = 0, None, 0.0
    for i, batch in enumerate(collector):
        if i == 0:
            start = time.perf_counter()  # envs built and warm
            setup = start - t0
            continue
        steps += batch.numel()
    seconds = time.perf_counter() - start
    collector.shutdown()
    row = {"workers": workers, "agent_steps": steps, "seconds": seconds, "steps_per_second": steps / seconds,
           "frames_per_second": steps * cfg.action_repeat / seconds, "setup_seconds": setup}
    print(f"workers {workers}: {row['steps_per_second']:.1f} agent steps/s = {row['frames_per_second']:.1f} frames/s "
          f"({steps} steps in {seconds:.1f} s; setup {setup:.1f} s)", flush=True)
    return row


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="button-press-topdown-wall")
    p.add_argument("--preset", default="cpu", choices=["debug", "cpu", "paper"])
    p.add_argument("--set", nargs="*", default=[], help="more key=value options of recipes/mbpo_metaworld.py")
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2, 4])
    p.add_argument("--steps", type=int, default=400, help="agent steps timed per worker count")
    p.add_argument("--with-policy", action="store_true", help="act with the DrQ-v2 policy")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="outputs/bench_collector")
    args = p.parse_args(argv)
    result = throughput(args)
    print(f"json: {write_json(Path(args.out) / 'throughput.json', result, indent=2)}")
    return result


if __name__ == "__main__":
    main()

"""Imagined frames per second of the goal planner on a world-model env: with shared candidate
prefixes and the KV cache (the env's defaults), with the cache but every candidate on its own
(``share_prefixes=False``), with neither (every step of every candidate recomputes from its
token window), and TorchRL's own ``CEMPlanner`` on the same env (it samples Gaussian actions,
projects them on the one-hot spec and ranks by the reward head: a speed reference only).

    python benchmarks/planning_throughput.py --models coco=outputs/study/equal_compute/seed0/coco/checkpoint
    python benchmarks/planning_throughput.py --random-init          # an untrained tiny model (speed only)
    python benchmarks/planning_throughput.py --set planner=exhaustive horizon=3

The planner's settings are ``recipes/plan_worldmodel.py``'s (``--preset``, then ``--set
key=value``); the context of every timed decision is a real held-out MiniGrid frame. Writes
``<out>/throughput.json``.
"""

from __future__ import annotations

import argparse
import time
import traceback
from pathlib import Path

import torch

from coco_rl.io import write_json

# throughput modes: the env shares candidates' prefixes (the default), caches per candidate, or recomputes per step
SHARED, CACHE, NAIVE = "shared prefixes + cache", "per candidate + cache", "per candidate, no cache"
TORCHRL, TORCHRL_FLOAT = "torchrl CEMPlanner", "torchrl CEM, float 1-hot"


def _model(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise SystemExit(f"--models takes name=DIR, got {item!r}")
    name, path = item.split("=", 1)
    if not Path(path).is_dir():
        raise SystemExit(f"--models {name}={path}: no such checkpoint folder")
    return name, path


def throughput(args) -> dict:
    """Imagined frames/s of the planner with and without the KV cache, and of TorchRL's CEMPlanner."""
    from torchrl.envs import DTypeCastTransform, TransformedEnv
    from torchrl.modules.planners import CEMPlanner

    from coco_rl.envs import CoCoWorldModelEnv
    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.planning import CategoricalCEMPlanner, ExhaustivePlanner
    from coco_rl.planning.minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask
    from coco_rl.planning.recipe import model_steps_per_decision, parse_plan_args

    cfg = parse_plan_args([f"preset={args.preset}", "checkpoint=simulator", *args.set])
    ep = MiniGridGoalTask(MiniGridGoalConfig(episodes=1, seed=cfg.seed, data=cfg.data, data_seed=cfg.data_seed,
                                             train_seeds=cfg.train_seeds)).episode(0)
    frame = ep.start_image  # a real held-out frame: the context of every timed decision
    models = dict(_model(item) for item in args.models or [])
    if not models or args.random_init:
        # the untrained tiny model (speed does not depend on the weights) whose window holds the
        # context and the whole plan (max_frames = 1 + horizon), so that the cache can follow a rollout
        torch.manual_seed(0)
        models[f"tiny init, {1 + cfg.horizon} frames"] = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=cfg.horizon))
    kind = "cem" if cfg.planner == "auto" else cfg.planner
    steps = model_steps_per_decision(cfg)
    rows = []
    for name, ckpt in models.items():
        for mode in (SHARED, CACHE, NAIVE, TORCHRL, TORCHRL_FLOAT):
            env = CoCoWorldModelEnv(ckpt, device=cfg.device, use_cache=(mode != NAIVE), share_prefixes=(mode == SHARED))
            ctx = frame.unsqueeze(0).expand(env.model.config.context_frames, -1, -1, -1).contiguous()
            start = env.context(ctx.to(env.device))
            if mode in (TORCHRL, TORCHRL_FLOAT):
                if kind == "exhaustive":
                    rows.append({"model": name, "mode": mode, "note": "not run: TorchRL has no exhaustive planner"})
                    continue
                # TorchRL's CEM draws Gaussian actions in the spec's dtype (int64 here); the second try
                # casts the one-hot spec to float so that its samples can be projected
                target = env if mode == TORCHRL else TransformedEnv(
                    env, DTypeCastTransform(torch.long, torch.float32, in_keys_inv=["action"]))
                planner = CEMPlanner(target, planning_horizon=cfg.horizon, optim_steps=cfg.iterations,
                                     num_candidates=cfg.samples, top_k=cfg.elites)
            elif kind == "exhaustive":
                planner = ExhaustivePlanner(env, goal=ep.goal_image, horizon=cfg.horizon)
            else:
                planner = CategoricalCEMPlanner(env, goal=ep.goal_image, horizon=cfg.horizon, samples=cfg.samples,
                                                iterations=cfg.iterations, elites=cfg.elites, seed=0)
            try:
                planner(start.clone())  # warm-up
                env.cache_hits = env.cache_misses = 0
                rows_before = env.rows_computed
                times = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    planner(start.clone())
                    times.append(time.perf_counter() - t0)
            except Exception as err:  # TorchRL's planner on a one-hot env: record why it cannot run
                where = traceback.extract_tb(err.__traceback__)[-1]
                rows.append({"model": name, "mode": mode, "note": f"cannot run: {type(err).__name__}: {err} "
                             f"(in {Path(where.filename).name}:{where.lineno} {where.name})"})
                continue
            best = min(times)
            run, asked = (a - b for a, b in zip(env.rows_computed, rows_before))
            rows.append({"model": name, "mode": mode, "seconds_per_decision": best, "frames_per_decision": steps,
                         "rows_run_share": run / max(asked, 1),
                         "frames_per_second": steps / best, "cache_hits": env.cache_hits,
                         "cache_misses": env.cache_misses, "max_frames": env.max_frames,
                         "note": "ranks by the reward head" if mode in (TORCHRL, TORCHRL_FLOAT) else ""})
    return {"planner": kind, "samples": cfg.samples, "horizon": cfg.horizon, "iterations": cfg.iterations,
            "threads": cfg.threads, "rows": rows}


def throughput_table(res: dict) -> str:
    lines = [f"imagined frames/s of one decision ({res['planner']}, {res['samples']} samples x horizon {res['horizon']} x "
             f"{res['iterations']} iterations; best of the repeats, {res['threads'] or 'default'} thread(s))",
             f"{'model':<22}{'mode':<26}{'s/decision':>11}{'frames/s':>10}{'rows run':>9}{'hits':>6}{'misses':>8}  note"]
    for r in res["rows"]:
        if "frames_per_second" in r:
            lines.append(f"{r['model'][:21]:<22}{r['mode']:<26}{r['seconds_per_decision']:>11.3f}{r['frames_per_second']:>10.0f}"
                         f"{r['rows_run_share']:>9.2f}{r['cache_hits']:>6}{r['cache_misses']:>8}  {r['note']}")
        else:
            lines.append(f"{r['model'][:21]:<22}{r['mode']:<26}{'-':>11}{'-':>10}{'':>9}{'':>6}{'':>8}  {r['note']}")
    lines.append("rows run: the share of the candidates' imagined rows the transformer ran (shared prefixes run each "
                 "distinct (window, action) once under greedy decoding)")
    base = {r["model"]: r for r in res["rows"] if r["mode"] == NAIVE and "frames_per_second" in r}
    for r in res["rows"]:
        if r["mode"] in (SHARED, CACHE) and "frames_per_second" in r and r["model"] in base:
            lines.append(f"{r['model']}: {r['mode']} / per-candidate recomputation = "
                         f"{r['frames_per_second'] / base[r['model']]['frames_per_second']:.2f}x")
    cached = [r for r in res["rows"] if r["mode"] == CACHE and "cache_hits" in r]
    for r in cached:
        if r["cache_hits"] == 0:
            lines.append(f"note: {r['model']}: the cache never hit. Its window holds max_frames={r['max_frames']} frames, "
                         "and every step either starts fresh candidates or slides the full window, which recomputes "
                         "(docs/world_model.md); cache and no cache then do the same work")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=None, metavar="NAME=DIR", help="world-model checkpoints")
    parser.add_argument("--random-init", action="store_true",
                        help="also an untrained tiny model whose window holds the whole plan")
    parser.add_argument("--preset", default="cpu", help="the planner's defaults (recipes/plan_worldmodel.py's presets)")
    parser.add_argument("--set", nargs="*", default=[], help="more key=value planner options (samples, horizon, ...)")
    parser.add_argument("--repeats", type=int, default=3, help="timed decisions per row")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    parser.add_argument("--out", default="outputs/bench/planning")
    args = parser.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    args.set = [*args.set, f"threads={args.threads}"]
    res = throughput(args)
    print(throughput_table(res))
    print(f"json: {write_json(Path(args.out) / 'throughput.json', res)}")
    return res


if __name__ == "__main__":
    main()

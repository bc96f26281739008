"""Goal-image planning benchmark: MiniGrid goal reaching on held-out rooms with the true
simulator, a random policy and world-model checkpoints, the same planner and budget for
every model.

    python benchmarks/planning.py --paired-root outputs/paired_study/equal_compute --seeds 0 1 2 3 4
    python benchmarks/planning.py --models baseline=DIR coco=DIR --seeds 0 1 2
    python benchmarks/planning.py --paired-root outputs/paired_study/equal_compute --report   # tables only
    python benchmarks/planning.py --throughput --models coco=DIR --random-init   # frames/s: cache, no cache, TorchRL CEM

Every (planner, seed) cell is ``recipes/plan_worldmodel.py`` (:func:`~coco_rl.planning.recipe.run_planning`)
on the MiniGrid task with seed ``k``: the episodes (rooms, start and goal poses) depend on
the seed only, so every planner of a seed faces the same episodes (paired), and the seed
also seeds the planner. ``--paired-root R`` takes the models ``R/seed{k}/{label}/checkpoint``
for every ``label`` found under ``R/seed{k}`` (the paired study's ``baseline`` and ``coco``,
trained on the same data and tokenizer for seed ``k``); ``--models name=DIR`` uses ``DIR``
for every seed. Rows: success rate per planner, its mean over seeds with a 95%
t-interval, normalised by the true simulator's success, the seconds per decision (mean
and max), and every model's paired difference to ``baseline`` by seed
(:func:`~coco_rl.evaluation.stats.paired_difference`).

``--preset`` picks the planner's defaults: ``cpu`` (the default, below), or VP²'s settings for
a GPU, ``vp2`` (CEM, 200 samples x 3 iterations, 10 elites, horizon 10) and ``vp2_mppi`` (MPPI,
200 x 1, horizon 10); ``--planner``, ``--samples``, ``--iterations``, ``--elites`` and
``--horizon`` override it.

Resumable: a cell is done when its ``results.json`` exists (written atomically, last); a
done cell run with other options stops with an error naming them. Writes
``<out>/cells/<planner>/seed<k>/``, ``<out>/planning.json``, ``<out>/planning.md`` and
``<out>/planning.png``. Defaults keep one decision of the tiny model under 2 s on 2 CPU
cores (categorical CEM, 64 samples x horizon 4 x 2 iterations, greedy decoding, one torch
thread; the benchmark prints the measured times).

``--throughput``: imagined frames per second of the planner on a world-model env with
shared candidate prefixes and the KV cache (the env's defaults), with the cache but every
candidate on its own (``share_prefixes=False``), and with neither (every step of every
candidate recomputes from its token window: naive per-candidate recomputation), and of TorchRL's own ``CEMPlanner`` on the same env (it samples Gaussian actions,
projects them on the one-hot spec and ranks by the reward head: a speed reference only).

``--task`` names the tasks: ``minigrid`` (the default) and/or MetaWorld task names (VP²-style:
the goal is the scripted expert's frame from the episode's seeded reset, success is
MetaWorld's ``success`` at any step; cells ``<out>/cells/<task>/<planner>/seed<k>/``). Every
seed plans the same MetaWorld test resets (paired), with its own models and planner seed.
MetaWorld has no simulator row: its MuJoCo state is not copied per candidate, so the
MetaWorld rows compare the models with the random policy, unnormalised::

    MUJOCO_GL=egl python benchmarks/planning.py --task button-press-topdown-wall coffee-push \
        --paired-root outputs/paired_metaworld/metaworld --labels baseline coco --seeds 0 1 2 \
        --episodes 4 --max-steps 40 --horizon 5 --out outputs/bench/planning_metaworld
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import traceback
from pathlib import Path

import torch

from coco_rl.io import atomic_file, differing_options, label_slug, write_json
from coco_rl.models.transformer import READOUTS
from coco_rl.evaluation.stats import format_difference, mean_interval, paired_difference
from coco_rl.planning.recipe import PLAN_PRESETS, RETIRED, PlanConfig, check_config, model_steps_per_decision, run_planning

SIMULATOR, RANDOM = "true simulator", "random policy"
# the planner options a --preset sets where they are not given
PRESET_FIELDS = ("planner", "samples", "iterations", "elites", "horizon")
# throughput modes: the env shares candidates' prefixes (the default), caches per candidate, or recomputes per step
SHARED, CACHE, NAIVE = "shared prefixes + cache", "per candidate + cache", "per candidate, no cache"
TORCHRL, TORCHRL_FLOAT = "torchrl CEMPlanner", "torchrl CEM, float 1-hot"
# options a finished cell must share with the run asking for it (the others only place or show it)
IGNORED = ("out", "progress", "strips", "threads", "device")
# options the task never reads: a cell run when their defaults were other values is still the same cell
UNREAD = {"minigrid": ("max_steps", "expert_steps"),
          "metaworld": ("min_distance", "max_distance", "step_limit", "data", "train_seeds")}
# the planners every model is paired with: (label, key of its differences in the summary)
REFERENCES = (("baseline", "baseline"), (RANDOM, "random"))


def planners(args, task: str = "minigrid") -> dict[str, dict[int, str]]:
    """``label -> {seed: checkpoint}`` (``simulator`` / ``random`` / a folder); no simulator off MiniGrid."""
    out = {SIMULATOR: {s: "simulator" for s in args.seeds}} if task == "minigrid" else {}
    out[RANDOM] = {s: "random" for s in args.seeds}
    keep = getattr(args, "labels", None)
    for item in args.models or []:
        if "=" not in item:
            raise SystemExit(f"--models takes name=DIR, got {item!r}")
        name, path = item.split("=", 1)
        if not Path(path).is_dir():
            raise SystemExit(f"--models {name}={path}: no such checkpoint folder")
        out[name] = {s: path for s in args.seeds}
    if args.paired_root:
        root = Path(args.paired_root)
        for seed in args.seeds:
            folder = root / f"seed{seed}"
            labels = sorted(p.name for p in folder.iterdir() if (p / "checkpoint").is_dir()) if folder.is_dir() else []
            if keep:
                labels = [label for label in labels if label in keep]
            if not labels:
                raise SystemExit(f"--paired-root {root}: no {folder}/<label>/checkpoint folders for seed {seed}")
            for label in labels:
                out.setdefault(label, {})[seed] = str(folder / label / "checkpoint")
        for label, seeds in out.items():
            missing = sorted(set(args.seeds) - set(seeds))
            if missing:
                raise SystemExit(f"--paired-root {root}: model {label!r} has no checkpoint for seeds {missing}")
    return out


def apply_preset(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the planner options left unset (``None``) from ``--preset`` (a :data:`PLAN_PRESETS`
    entry; ``auto`` is recorded as ``cem``, so that the cpu preset's cells match those run before
    the option existed)."""
    base = PLAN_PRESETS[args.preset]()
    for name in PRESET_FIELDS:
        if getattr(args, name) is None:
            value = getattr(base, name)
            setattr(args, name, "cem" if (name, value) == ("planner", "auto") else value)
    return args


def cell_dir(args, task: str, label: str, seed: int) -> Path:
    """MiniGrid's cells keep their first layout (``cells/<planner>/seed<k>``); other tasks nest by task."""
    parts = () if task == "minigrid" else (label_slug(task),)
    return Path(args.out, "cells", *parts, label_slug(label), f"seed{seed}")


def cell_config(args, checkpoint: str, seed: int, out: Path, task: str = "minigrid") -> PlanConfig:
    fields = dict(checkpoint=checkpoint, task=task, planner=args.planner, samples=args.samples,
                  iterations=args.iterations, elites=args.elites, horizon=args.horizon, episodes=args.episodes,
                  tie_tolerance=getattr(args, "tie_tolerance", 0.0),
                  tile=getattr(args, "tile", 0), tile_threshold=getattr(args, "tile_threshold", 0.01),
                  on_done=getattr(args, "on_done", "ignore"),
                  seed=seed, data_seed=args.data_seed, strips=args.strips, threads=args.threads, out=str(out),
                  device=args.device, progress=False, action_repeat=getattr(args, "action_repeat", 1),
                  # only a world model reads it: the simulator's and random policy's cells stay shared
                  readout="" if checkpoint in ("simulator", "random") else getattr(args, "readout", ""))
    if task == "minigrid":
        fields.update(min_distance=args.min_distance, max_distance=args.max_distance, data=args.data,
                      train_seeds=args.train_seeds)
    else:
        fields.update(max_steps=args.max_steps, expert_steps=args.expert_steps)
    cfg = PlanConfig(**fields)
    check_config(cfg)
    return cfg


def run_cell(args, label: str, seed: int, checkpoint: str, task: str = "minigrid") -> dict:
    out = cell_dir(args, task, label, seed)
    cfg = cell_config(args, checkpoint, seed, out, task)
    done = out / "results.json"
    if done.exists():
        old = json.loads(done.read_text())["config"]
        old = {k: v for k, v in old.items() if not (k in RETIRED and v == RETIRED[k])}  # retired, and off there
        unread = UNREAD["minigrid" if task == "minigrid" else "metaworld"]
        diff = differing_options(old, vars(cfg), ignore=IGNORED + unread, defaults=dataclasses.asdict(PlanConfig()))
        if diff:
            detail = ", ".join(f"{k}={a!r} (now {b!r})" for k, (a, b) in diff.items())
            raise SystemExit(f"{done}: cell {label!r} seed {seed} was run with other options: {detail}; "
                             "delete it or pick another --out")
        return json.loads(done.read_text())
    if args.report:
        return {}
    t0 = time.perf_counter()
    result = run_planning(cfg)
    s = result["summary"]
    print(f"{task} {label:<16} seed {seed}: success {s['successes']}/{s['episodes']}, "
          f"{s['seconds_per_decision']:.3f} s/decision (max {s['max_seconds_per_decision']:.3f}), "
          f"{time.perf_counter() - t0:.0f}s", flush=True)
    return result


def row(label: str, seed: int, result: dict) -> dict:
    s = result["summary"]
    return {"label": label, "seed": seed, "success_rate": s["success_rate"], "successes": s["successes"],
            "episodes": s["episodes"], "seconds_per_decision": s["seconds_per_decision"],
            "max_seconds_per_decision": s["max_seconds_per_decision"], "decisions": s["decisions"],
            "mean_steps_success": s["mean_steps_success"], "checkpoint": result["config"]["checkpoint"],
            "goal_error_ratio": s.get("goal_error_ratio", float("nan"))}


def summary(rows: list[dict]) -> dict:
    by: dict[str, dict[int, dict]] = {}
    for r in rows:
        by.setdefault(r["label"], {})[r["seed"]] = r
    sim = by.get(SIMULATOR, {})
    out = {}
    for label, seeds in by.items():
        rs = [seeds[s] for s in sorted(seeds)]
        ci = mean_interval([r["success_rate"] for r in rs])
        common = sorted(set(seeds) & set(sim))
        sim_mean = sum(sim[s]["success_rate"] for s in common) / len(common) if common else float("nan")
        mine = sum(seeds[s]["success_rate"] for s in common) / len(common) if common else float("nan")
        decisions = sum(r["decisions"] for r in rs)
        out[label] = {
            "seeds": sorted(seeds), "success": ci,
            # the ratio of mean successes over the seeds both ran (a per-seed ratio breaks at 0)
            "normalised": mine / sim_mean if sim_mean and sim_mean == sim_mean else float("nan"),
            "seconds_per_decision": sum(r["seconds_per_decision"] * r["decisions"] for r in rs) / decisions if decisions else float("nan"),
            "max_seconds_per_decision": max(r["max_seconds_per_decision"] for r in rs),
            # cells run before the goal error was recorded have none
            "goal_error_ratio": mean_interval([r.get("goal_error_ratio", float("nan")) for r in rs]),
        }
    # every model against the baseline model and against the random policy, paired by seed
    for ref, key in REFERENCES:
        for label, seeds in by.items():
            common = sorted(set(seeds) & set(by.get(ref, {})))
            if label in (ref, SIMULATOR, RANDOM) or len(common) < 2:
                continue
            other = by[ref]
            out[label][f"minus_{key}"] = paired_difference([seeds[s]["success_rate"] for s in common],
                                                           [other[s]["success_rate"] for s in common])
            ours = [seeds[s].get("goal_error_ratio", float("nan")) for s in common]
            theirs = [other[s].get("goal_error_ratio", float("nan")) for s in common]
            if all(v == v for v in ours + theirs):
                out[label][f"goal_error_minus_{key}"] = paired_difference(ours, theirs)
    return out


def _interval(ci: dict | None) -> str:
    if not ci or ci["mean"] != ci["mean"]:
        return "n/a"
    return f"{ci['mean']:.3f}" + (f" [{ci['low']:.3f}, {ci['high']:.3f}]" if ci["low"] is not None else "")


def report(args, summ: dict, task: str = "minigrid") -> str:
    budget = (f"all 4^{args.horizon} sequences" if args.planner == "exhaustive"
              else f"{args.samples} samples x horizon {args.horizon} x {args.iterations} iterations")
    if task == "minigrid":
        head = (f"MiniGrid goal reaching: {args.episodes} episodes per seed (held-out rooms, goals {args.min_distance}-"
                f"{args.max_distance} moves, 2x distance steps)")
    else:
        head = (f"MetaWorld {task}: {args.episodes} test resets per seed (goal: the expert's frame after "
                f"{args.expert_steps} steps, {args.max_steps} steps allowed, action repeat "
                f"{getattr(args, 'action_repeat', 1)}; no simulator planner: not normalised)")
    lines = [f"{head}, planner {args.planner} ({budget}), {args.threads or 'default'} torch thread(s)", "",
             "| planner | seeds | success (mean [95% t-interval, clipped to 0..1]) | normalised by simulator | s / decision (mean, max) | goal error left (final / start) |",
             "|---|---|---|---|---|---|"]
    for label, s in summ.items():
        ci = s["success"]
        interval = f" [{max(ci['low'], 0.0):.3f}, {min(ci['high'], 1.0):.3f}]" if ci["low"] is not None else ""
        norm = f"{s['normalised']:.3f}" if s["normalised"] == s["normalised"] else "n/a"
        lines.append(f"| {label} | {','.join(map(str, s['seeds']))} | {ci['mean']:.3f}{interval} | {norm} | "
                     f"{s['seconds_per_decision']:.3f}, {s['max_seconds_per_decision']:.3f} | {_interval(s['goal_error_ratio'])} |")
    for ref, key in REFERENCES:
        diffs = [(label, s[f"minus_{key}"]) for label, s in summ.items() if f"minus_{key}" in s]
        if diffs:
            lines += ["", f"Paired by seed (the same episodes), success rate minus the {ref}'s, mean [95% t-interval]:", ""]
            lines += [f"- {label} − {ref}: {format_difference(d)}" for label, d in diffs]
        diffs = [(label, s[f"goal_error_minus_{key}"]) for label, s in summ.items() if f"goal_error_minus_{key}" in s]
        if diffs:
            lines += ["", f"Goal error left (final / start; lower is closer to the goal) minus the {ref}'s, paired by seed:", ""]
            lines += [f"- {label} − {ref}: {format_difference(d)}" for label, d in diffs]
    return "\n".join(lines) + "\n"


def plot(summ: dict, path: Path, task: str = "minigrid"):
    from coco_rl.viz import _pyplot, save_figure

    plt = _pyplot()
    labels = list(summ)
    fig, ax = plt.subplots(figsize=(1.3 * len(labels) + 1.5, 3.2))
    means = [summ[lb]["success"]["mean"] for lb in labels]
    # the t-interval clipped to [0, 1] (a success rate), none for a single seed
    low = [max(summ[lb]["success"]["low"], 0.0) if summ[lb]["success"]["low"] is not None else m for lb, m in zip(labels, means)]
    high = [min(summ[lb]["success"]["high"], 1.0) if summ[lb]["success"]["high"] is not None else m for lb, m in zip(labels, means)]
    err = [[m - lo for m, lo in zip(means, low)], [hi - m for m, hi in zip(means, high)]]
    colors = ["#2ca02c" if lb == SIMULATOR else "#7f7f7f" if lb == RANDOM else "#1f77b4" for lb in labels]
    ax.bar(range(len(labels)), means, yerr=err, capsize=4, color=colors)
    if SIMULATOR in summ:
        ax.axhline(summ[SIMULATOR]["success"]["mean"], color="#2ca02c", linestyle="--", linewidth=0.8)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels([f"{lb}\n{summ[lb]['seconds_per_decision']:.2f} s/decision" for lb in labels], fontsize=8)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.05)
    title = "MiniGrid goal reaching" if task == "minigrid" else f"MetaWorld {task}"
    note = "; dashed: the true simulator" if SIMULATOR in summ else ""
    fig.suptitle(f"{title} (mean over seeds, 95% t-interval{note})", fontsize=9)
    return save_figure(fig, path)


# ------------------------------------------------------------------------ throughput
def throughput(args) -> dict:
    """Imagined frames/s of the planner with and without the KV cache, and of TorchRL's CEMPlanner."""
    from torchrl.envs import DTypeCastTransform, TransformedEnv
    from torchrl.modules.planners import CEMPlanner

    from coco_rl.envs import CoCoWorldModelEnv
    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.planning import CategoricalCEMPlanner, ExhaustivePlanner
    from coco_rl.planning.minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask

    ep = MiniGridGoalTask(MiniGridGoalConfig(episodes=1, seed=args.seeds[0], data=args.data, data_seed=args.data_seed,
                                             train_seeds=args.train_seeds)).episode(0)
    frame = ep.start_image  # a real held-out frame: the context of every timed decision
    models = {k: v[args.seeds[0]] for k, v in planners(args).items() if k not in (SIMULATOR, RANDOM)}
    if not models or args.random_init:
        # the untrained tiny model (speed does not depend on the weights) whose window holds the
        # context and the whole plan (max_frames = 1 + horizon), so that the cache can follow a rollout
        torch.manual_seed(0)
        models[f"tiny init, {1 + args.horizon} frames"] = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=args.horizon))
    cfg = cell_config(args, "simulator", args.seeds[0], Path(args.out))
    steps = model_steps_per_decision(cfg)
    rows = []
    for name, ckpt in models.items():
        for mode in (SHARED, CACHE, NAIVE, TORCHRL, TORCHRL_FLOAT):
            env = CoCoWorldModelEnv(ckpt, device=args.device, use_cache=(mode != NAIVE), share_prefixes=(mode == SHARED))
            ctx = frame.unsqueeze(0).expand(env.model.config.context_frames, -1, -1, -1).contiguous()
            start = env.context(ctx.to(env.device))
            if mode in (TORCHRL, TORCHRL_FLOAT):
                if args.planner == "exhaustive":
                    rows.append({"model": name, "mode": mode, "note": "not run: TorchRL has no exhaustive planner"})
                    continue
                # TorchRL's CEM draws Gaussian actions in the spec's dtype (int64 here); the second try
                # casts the one-hot spec to float so that its samples can be projected
                target = env if mode == TORCHRL else TransformedEnv(
                    env, DTypeCastTransform(torch.long, torch.float32, in_keys_inv=["action"]))
                planner = CEMPlanner(target, planning_horizon=args.horizon, optim_steps=args.iterations,
                                     num_candidates=args.samples, top_k=args.elites)
            elif args.planner == "exhaustive":
                planner = ExhaustivePlanner(env, goal=ep.goal_image, horizon=args.horizon)
            else:
                planner = CategoricalCEMPlanner(env, goal=ep.goal_image, horizon=args.horizon, samples=args.samples,
                                                iterations=args.iterations, elites=args.elites, seed=0)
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
    return {"planner": args.planner, "samples": args.samples, "horizon": args.horizon, "iterations": args.iterations,
            "threads": args.threads, "rows": rows}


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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=None, metavar="NAME=DIR", help="checkpoints used for every seed")
    parser.add_argument("--paired-root", default=None, help="a paired study folder: seed{k}/{label}/checkpoint")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per (planner, seed) cell")
    parser.add_argument("--task", nargs="+", default=["minigrid"], help="minigrid and/or MetaWorld task names")
    parser.add_argument("--labels", nargs="+", default=None, help="--paired-root: only these model labels")
    parser.add_argument("--preset", choices=sorted(set(PLAN_PRESETS) - {"debug"}), default="cpu",
                        help="the planner's defaults: cpu (fits 2 cores), vp2 (VP²'s CEM), vp2_mppi (VP²'s MPPI); "
                             "--planner, --samples, --iterations, --elites and --horizon override them")
    parser.add_argument("--planner", choices=["cem", "exhaustive", "mppi"], default=None,
                        help="cem: categorical CEM on MiniGrid, VP²'s CEM on MetaWorld; mppi: MetaWorld only")
    parser.add_argument("--samples", type=int, default=None)
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--elites", type=int, default=None)
    parser.add_argument("--tie-tolerance", type=float, default=0.0,
                        help="categorical CEM: a random sample among those within this relative cost of the best")
    parser.add_argument("--tile", type=int, default=0,
                        help="count the tiles of this side (pixels) that differ from the goal instead of VP²'s summed error")
    parser.add_argument("--tile-threshold", type=float, default=0.01,
                        help="--tile: mean squared difference (0..1) above which a tile differs")
    parser.add_argument("--on-done", choices=["ignore", "fail"], default="ignore",
                        help="fail: a plan whose env ends its episode (a model's termination head; MiniGrid's GOAL tile "
                             "in the simulator and the real env) missed the goal")
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--min-distance", type=int, default=3)
    parser.add_argument("--max-distance", type=int, default=8)
    parser.add_argument("--data", default="", help="the Mini-SSMB folder the models trained on (exact held-out rooms)")
    parser.add_argument("--data-seed", type=int, default=0, help="base seed of the models' training data")
    parser.add_argument("--max-steps", type=int, default=100,
                        help="MetaWorld: real steps per episode (the experts need 52-65 on the paper tasks)")
    parser.add_argument("--expert-steps", type=int, default=100, help="MetaWorld: expert steps to the goal frame")
    parser.add_argument("--action-repeat", type=int, default=1, help="real steps per planned action")
    parser.add_argument("--train-seeds", type=int, default=6000)
    parser.add_argument("--strips", type=int, default=2, help="PNG strips of the first N episodes of each cell")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default="outputs/bench/planning")
    parser.add_argument("--report", action="store_true", help="tables from the finished cells only")
    parser.add_argument("--throughput", action="store_true", help="imagined frames/s: cache, no cache, TorchRL CEM")
    parser.add_argument("--repeats", type=int, default=3, help="timed decisions per throughput row")
    parser.add_argument("--readout", choices=READOUTS, default="",
                        help="the world models' greedy readout (mean: each FSQ digit's expectation, rounded); "
                             "default: each checkpoint's own")
    parser.add_argument("--random-init", action="store_true",
                        help="throughput: also an untrained tiny model whose window holds the whole plan")
    args = apply_preset(parser.parse_args(argv))
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    if args.throughput:
        res = throughput(args)
        print(throughput_table(res))
        print(f"json: {write_json(out / 'throughput.json', res)}")
        return
    texts, results = [], {}
    for task in args.task:
        rows = []
        for seed in args.seeds:
            for label, ckpts in planners(args, task).items():
                result = run_cell(args, label, seed, ckpts[seed], task)
                if result:
                    rows.append(row(label, seed, result))
        if not rows:
            print(f"{task}: no finished cells under {out / 'cells'}")
            continue
        summ = summary(rows)
        texts.append(report(args, summ, task))
        print(texts[-1])
        name = "planning.png" if task == "minigrid" else f"planning_{label_slug(task)}.png"
        print(f"plot: {plot(summ, out / name, task)}")
        results[task] = {"rows": rows, "summary": summ}
    if not results:
        raise SystemExit(f"no finished cells under {out / 'cells'}")
    # a MiniGrid-only run keeps the first layout of planning.json (rows, summary at the top)
    body = results["minigrid"] if list(results) == ["minigrid"] else {"tasks": results}
    write_json(out / "planning.json", {"options": vars(args), **body}, default=float)
    with atomic_file(out / "planning.md") as tmp:
        tmp.write_text("\n".join(texts))
    print(f"json: {out / 'planning.json'}")


if __name__ == "__main__":
    main()

"""DrQ-v2 against MBPO with the baseline and the CoCo world model on MetaWorld (issue 13), and
the collectors' environment throughput with 1, 2 and 4 workers.

    python benchmarks/mbpo.py --set demos=5                     # CPU scale: 2 tasks x 3 seeds x 3 methods, 5 demonstrations
    python benchmarks/mbpo.py --report                          # the table and curves of what has run
    python benchmarks/mbpo.py --throughput --workers 1 2 4      # env steps/s per worker count
    python benchmarks/mbpo.py --preset paper --tasks button-press-topdown-wall coffee-push door-lock hammer \\
        handle-pull-side plate-slide --seeds 0 1 2 3 4 --frames 100000 --set demos=5 device=cuda   # full protocol

Every run is ``recipes/mbpo_metaworld.py`` in its own process (``--threads`` torch threads),
one at a time, under ``<out>/<task>/<method>/seed<seed>``. Resumable: a run whose
``metrics.json`` reached ``--frames`` is skipped, one with a saved ``state/`` continues
(``resume=true``), others start. The methods: ``drqv2`` (model-free), ``mbpo-baseline``
(MBPO, the world model trained with the plain cross-entropy), ``mbpo-coco`` (MBPO, CoCo's
objective). Success rates (success at any step of an evaluation episode) are read at the
``--at`` frame counts (multiples of ``eval_every``; the last evaluation at or before) and
reported as the mean over seeds with its 95% t-interval; MBPO-CoCo against MBPO-baseline
and against DrQ-v2 also as paired differences (same seed: same env starts and
initialisation). Writes ``<out>/summary.json``, ``<out>/summary.md`` and ``<out>/curves.png``.

``--results DIR`` keeps the study's record outside ``--out``: each run that finishes has its
``metrics.json`` copied to ``DIR/<task>/<method>/seed<seed>/``, and a run recorded there
(with ``--frames`` reached) is done: it is not run again and the report reads it. A recorded
run of other options (``--set``, ``--preset``, ...) stops the benchmark, naming them. The
repository's record of the CPU study is ``benchmarks/results/mbpo`` (the cells finished so
far, committed), so that the 18-cell study builds up across machines whose outputs are lost::

    MUJOCO_GL=egl python benchmarks/mbpo.py --set demos=5 checkpoint_every=2000 --threads 1 \
        --results benchmarks/results/mbpo --out outputs/bench_mbpo_detach

``--results DIR OTHER ...`` also draws on other studies' records: a run recorded in a later
folder counts when it is the same run (``config_differences``: an option the method never
reads, such as a world-model option for ``drqv2``, does not count); cells of other options
there are passed over. New runs are recorded in the first folder only. So MBPO studies that
change only the world model pair with the DrQ-v2 cells recorded once::

    python benchmarks/mbpo.py --report --set demos=5 mbpo.model.context_frames=2 ... --methods drqv2 mbpo-baseline mbpo-coco \
        --results benchmarks/results/mbpo_recipe benchmarks/results/mbpo

``--versus DIR`` (with the report) sets this study against another of other options: each
method's cells recorded in ``DIR`` (read as recorded, like ``--report`` reads its first
folder) join the table and the curves as ``<method> @ <DIR's name>``, and each method is paired
with its own cells there, seed by seed (``<method> - <method> @ <name>``). So a change of one
option (a shorter exploration schedule, say) is measured against the cells it changes::

    python benchmarks/mbpo.py --report --set demos=5 agent.std_frames=5000 --methods drqv2 \
        --results benchmarks/results/mbpo_drq_std5k --versus benchmarks/results/mbpo

``--mean-from F`` adds a column (and its paired differences): each run's mean success over
its evaluations from ``F`` frames to ``--frames``, steadier than one evaluation of 10 episodes.

``--throughput`` times TorchRL ``Collector``s with ``num_collectors`` = 1, 2, 4 (processes
on this machine; uniform random actions unless ``--with-policy``, which acts with the
DrQ-v2 policy of the preset) for ``--steps`` agent steps after a warm-up batch and
reports agent steps and simulator frames per second; ``<out>/throughput.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METHODS = {"drqv2": ["algo=drqv2"], "mbpo-baseline": ["algo=mbpo", "mbpo.loss.kind=baseline"],
           "mbpo-coco": ["algo=mbpo", "mbpo.loss.kind=coco"]}
CPU_TASKS = ("button-press-topdown-wall", "plate-slide")


def run_dir(out: Path, task: str, method: str, seed: int) -> Path:
    return out / task / method / f"seed{seed}"


def _status(path: Path, frames: int) -> str:
    metrics = path / "metrics.json"
    if metrics.is_file() and json.loads(metrics.read_text())["frames"] >= frames:
        return "done"
    return "resume" if (path / "state" / "state.json").is_file() else "new"


def run_config(args, task: str, method: str, seed: int):
    """The ``RLConfig`` that ``recipes/mbpo_metaworld.py`` builds for one run of the benchmark."""
    from coco_rl.rl.config import parse_overrides

    return parse_overrides([f"preset={args.preset}", f"task={task}", *METHODS[method], f"seed={seed}",
                            f"total_frames={args.frames}", *args.set])


def _read_record(args, path: Path, task: str, method: str, seed: int) -> tuple[dict, str]:
    """A recorded ``metrics.json`` and the options that make it another run than this one's
    (``config_differences``; ``""`` when it is the same run)."""
    from coco_rl.io import read_json
    from coco_rl.rl.runner import config_differences

    done = read_json(path, error=SystemExit, what="recorded run")
    if "config" not in done or "frames" not in done:
        raise SystemExit(f"{path} is not a finished run's metrics.json (no 'config' or 'frames')")
    return done, config_differences(done["config"], run_config(args, task, method, seed))


def _lent(args, task: str, method: str, seed: int) -> Path | None:
    """This run's ``metrics.json`` in a later ``--results`` folder: the first recorded there
    with the options asked for and ``--frames`` reached (other studies' cells are passed over)."""
    for root in (args.results or [])[1:]:
        path = run_dir(Path(root), task, method, seed) / "metrics.json"
        if path.is_file():
            done, diff = _read_record(args, path, task, method, seed)
            if not diff and done["frames"] >= args.frames:
                return path
    return None


def recorded(args, task: str, method: str, seed: int) -> Path | None:
    """The ``metrics.json`` that records this run with ``--frames`` reached: the first
    ``--results`` folder's (a record there of other options stops the benchmark, naming
    them; one short of ``--frames`` is this study's cell still to run), else one lent by a
    later folder (``_lent``); ``None`` when there is none."""
    if not args.results:
        return None
    path = run_dir(Path(args.results[0]), task, method, seed) / "metrics.json"
    if not path.is_file():
        return _lent(args, task, method, seed)
    done, diff = _read_record(args, path, task, method, seed)
    if diff:
        raise SystemExit(f"{path} records a run of other options ({diff}): pass the same --set / --preset, "
                         "or another --results")
    return path if done["frames"] >= args.frames else None


def record(args, task: str, method: str, seed: int) -> None:
    """Copy a finished run's ``metrics.json`` into ``--results`` (complete, then renamed)."""
    from coco_rl.io import write_json

    metrics = run_dir(Path(args.out), task, method, seed) / "metrics.json"
    done = json.loads(metrics.read_text())
    if done["frames"] >= args.frames:
        target = run_dir(Path(args.results[0]), task, method, seed) / "metrics.json"
        target.parent.mkdir(parents=True, exist_ok=True)
        write_json(target, done, indent=1)
        print(f"    recorded in {target}", flush=True)


def _metrics_path(args, task: str, method: str, seed: int) -> Path | None:
    """The run's ``metrics.json`` under ``--out``, else under the first ``--results`` folder,
    else one lent by a later folder (``_lent``), else ``None``."""
    for root in (args.out, *(args.results or [])[:1]):
        if (path := run_dir(Path(root), task, method, seed) / "metrics.json").is_file():
            return path
    return _lent(args, task, method, seed)


def run_all(args) -> None:
    out = Path(args.out)
    jobs = [(t, m, s) for t in args.tasks for m in args.methods for s in args.seeds]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    env.setdefault("MUJOCO_GL", "egl")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    for i, (task, method, seed) in enumerate(jobs):
        path = run_dir(out, task, method, seed)
        status = _status(path, args.frames)
        kept = recorded(args, task, method, seed)  # also stops on a record of other options
        if status == "done" and args.results and kept is None:
            record(args, task, method, seed)  # finished under --out before --results was given
        elif status != "done" and kept is not None:
            status = f"done (recorded in {kept})"
        print(f"[{i + 1}/{len(jobs)}] {task} {method} seed {seed}: {status}", flush=True)
        if status.startswith("done"):
            continue
        cmd = [sys.executable, str(ROOT / "recipes" / "mbpo_metaworld.py"), f"preset={args.preset}", f"task={task}",
               *METHODS[method], f"seed={seed}", f"total_frames={args.frames}", f"out={path}",
               f"progress={str(not args.quiet).lower()}", *args.set]
        if status == "resume":
            cmd.append("resume=true")
        start = time.perf_counter()
        rc = subprocess.run(cmd, env=env).returncode
        print(f"    exit {rc} after {time.perf_counter() - start:.0f} s", flush=True)
        if rc != 0 and not args.keep_going:
            raise SystemExit(f"run {path} failed (exit {rc}); rerun to resume it, or --keep-going")
        if rc == 0 and args.results:
            record(args, task, method, seed)


def _at(history: list[dict], frames: int) -> float | None:
    rows = [h for h in history if h["frames"] <= frames]
    return rows[-1]["success_rate"] if rows else None


def _reached(history: list[dict], frames: int) -> float | None:
    """``_at`` for a run that got to ``frames`` (``None`` for one stopped short of them)."""
    return _at(history, frames) if history[-1]["frames"] >= frames else None


def _value(history: list[dict], column: int | str, args) -> float | None:
    """A run's success at a frame count (``_reached``), or for the ``--mean-from`` column the
    mean over its evaluations from that frame count to ``--frames`` (only for a run that
    reached ``--frames``)."""
    if isinstance(column, int):
        return _reached(history, column)
    if history[-1]["frames"] < args.frames:
        return None
    values = [h["success_rate"] for h in history if args.mean_from <= h["frames"] <= args.frames]
    return sum(values) / len(values) if values else None


def _frames(column: int | str) -> str:
    """A column's frames as printed: ``20,000``, or the ``--mean-from`` column's own label."""
    return f"{column:,}" if isinstance(column, int) else column


def _column(column: int | str) -> str:
    return f"success @ {_frames(column)} frames" if isinstance(column, int) else f"success, {column} frames"


def report(args) -> dict:
    from coco_rl.evaluation.stats import format_difference, mean_interval, paired_difference

    out = Path(args.out)
    at = list(args.at or [args.frames])
    if args.mean_from is not None:  # a steadier figure than one evaluation of 10 episodes
        at.append(f"mean {args.mean_from:,}-{args.frames:,}")
    table, curves, paired = {}, {}, {}
    versus = Path(args.versus) if args.versus else None
    # the other study's cells, by label: '<method> @ <name>' -> method
    theirs = {f"{m} @ {versus.name}": m for m in args.methods} if versus else {}
    methods = [*args.methods, *theirs]
    for task in args.tasks:
        for method in methods:
            histories = {}
            for seed in args.seeds:
                if method in theirs:  # the other study's cell, as recorded there
                    path = run_dir(versus, task, theirs[method], seed) / "metrics.json"
                    path = path if path.is_file() else None
                else:
                    path = _metrics_path(args, task, method, seed)
                if path is not None:
                    histories[seed] = json.loads(path.read_text())["history"]
            if not histories:
                continue
            curves[(task, method)] = histories
            for frames in at:
                values = {s: v for s, h in histories.items() if (v := _value(h, frames, args)) is not None}
                if values:
                    table[(task, method, frames)] = {**mean_interval(list(values.values())), "per_seed": values}
        pairs = [("mbpo-coco", "mbpo-baseline"), ("mbpo-coco", "drqv2"), ("mbpo-baseline", "drqv2")]
        pairs += [(m, label) for label, m in theirs.items()]
        for a, b in pairs:
            for frames in at:
                x, y = table.get((task, a, frames)), table.get((task, b, frames))
                if x and y:
                    seeds = sorted(set(x["per_seed"]) & set(y["per_seed"]))
                    if len(seeds) >= 2:
                        paired[(task, a, b, frames)] = paired_difference([x["per_seed"][s] for s in seeds],
                                                                         [y["per_seed"][s] for s in seeds])
    lines = ["| task | method | " + " | ".join(_column(f) for f in at) + " |",
             "|---|---|" + "---|" * len(at)]
    for task in args.tasks:
        for method in methods:
            cells = []
            for frames in at:
                r = table.get((task, method, frames))
                if r is None:
                    cells.append("")
                elif r["low"] is None:  # one seed: no interval
                    cells.append(f"{r['mean']:.2f} (n=1)")
                else:
                    # a success rate lies in [0, 1]: so does the part of its interval worth printing
                    lo, hi = max(0.0, r["low"]), min(1.0, r["high"])
                    cells.append(f"{r['mean']:.2f} [{lo:.2f}, {hi:.2f}] (n={r['n']}; per seed "
                                 f"{' / '.join(f'{v:.1f}' for _, v in sorted(r['per_seed'].items()))})")
            if any(cells):
                lines.append(f"| {task} | {method} | " + " | ".join(cells) + " |")
    if paired:
        lines += ["", "| task | paired difference | frames | mean [95% CI] |", "|---|---|---|---|"]
        for (task, a, b, frames), r in paired.items():
            lines.append(f"| {task} | {a} - {b} | {_frames(frames)} | {format_difference(r)} |")
    text = "\n".join(lines)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(text + "\n")
    summary = {"table": [{"task": t, "method": m, "frames": f, **r} for (t, m, f), r in table.items()],
               "paired": [{"task": t, "a": a, "b": b, "frames": f, **r} for (t, a, b, f), r in paired.items()]}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if curves:
        _plot(curves, args.tasks, methods, out / "curves.png", dashed=set(theirs))
    return summary


def _plot(curves: dict, tasks, methods, path: Path, dashed: set = frozenset()) -> None:
    from coco_rl.evaluation.stats import mean_interval
    from coco_rl.viz import _pyplot

    plt = _pyplot()
    shown = [t for t in tasks if any((t, m) in curves for m in methods)]
    fig, axes = plt.subplots(1, len(shown), figsize=(4.5 * len(shown), 3.2), squeeze=False)
    for ax, task in zip(axes[0], shown):
        for method in methods:
            histories = curves.get((task, method))
            if not histories:
                continue
            grid = sorted({h["frames"] for hist in histories.values() for h in hist})
            stats = [mean_interval([v for hist in histories.values() if (v := _reached(hist, f)) is not None]
                                   or [float("nan")]) for f in grid]
            mean = [s["mean"] for s in stats]
            ax.plot(grid, mean, label=method, linestyle="--" if method in dashed else "-")
            if all(s["n"] >= 2 for s in stats):
                ax.fill_between(grid, [max(0.0, s["low"]) for s in stats], [min(1.0, s["high"]) for s in stats],
                                alpha=0.2)  # a success rate's interval, clipped to [0, 1] as in the table
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("frames")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"curves: {path}")


def throughput(args) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch
    from torchrl.collectors import Collector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    from coco_rl.rl.config import parse_overrides
    from coco_rl.rl.env import metaworld_env_fn

    torch.set_num_threads(args.threads)
    cfg = parse_overrides([f"preset={args.preset}", f"task={args.tasks[0]}", *args.set])
    env_fn = metaworld_env_fn(cfg.task, action_repeat=cfg.action_repeat, episode_steps=cfg.episode_steps,
                              frame_stack=cfg.agent.frame_stack, image_size=cfg.image_size)
    policy = None
    if args.with_policy:
        from coco_rl.rl import DrQV2Agent

        probe = env_fn()
        policy = DrQV2Agent(probe.action_spec, (3, cfg.image_size, cfg.image_size), cfg.agent).policy
        probe.close()
    rows = []
    for w in args.workers:
        fpb = w * cfg.collect_steps
        total = math.ceil(args.steps / fpb) * fpb + fpb  # the first batch is the warm-up
        kwargs = dict(frames_per_batch=fpb, total_frames=total, auto_register_policy_transforms=False)
        if w > 1:
            kwargs.update(num_collectors=w, sync=True)
            if policy is not None:  # as the recipe syncs its policy; a random policy has no weights
                kwargs["weight_sync_schemes"] = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        t0 = time.perf_counter()
        collector = Collector(env_fn, policy, **kwargs)
        steps, start = 0, None
        for i, batch in enumerate(collector):
            if i == 0:
                start = time.perf_counter()  # envs built and warm
                setup = start - t0
                continue
            steps += batch.numel()
        seconds = time.perf_counter() - start
        collector.shutdown()
        row = {"workers": w, "agent_steps": steps, "seconds": seconds, "steps_per_second": steps / seconds,
               "frames_per_second": steps * cfg.action_repeat / seconds, "setup_seconds": setup}
        rows.append(row)
        print(f"workers {w}: {row['steps_per_second']:.1f} agent steps/s = {row['frames_per_second']:.1f} frames/s "
              f"({steps} steps in {seconds:.1f} s; setup {setup:.1f} s)", flush=True)
    result = {"task": cfg.task, "policy": "DrQ-v2" if args.with_policy else "uniform random", "threads": args.threads,
              "cpu_count": os.cpu_count(), "collect_steps": cfg.collect_steps, "rows": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "throughput.json").write_text(json.dumps(result, indent=2))
    return result


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(CPU_TASKS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--preset", default="cpu", choices=["debug", "cpu", "paper"])
    p.add_argument("--frames", type=int, default=30_000, help="environment frames per run")
    p.add_argument("--at", nargs="+", type=int, default=[10_000, 20_000, 30_000],
                   help="frame counts of the table (multiples of eval_every)")
    p.add_argument("--set", nargs="*", default=[], help="more key=value options of every run")
    p.add_argument("--threads", type=int, default=2, help="torch threads per run")
    p.add_argument("--out", default="outputs/bench_mbpo")
    p.add_argument("--results", nargs="+", default=None,
                   help="records of finished runs' metrics.json (e.g. benchmarks/results/mbpo): runs recorded there "
                   "with these options are done; runs finished here are copied into the first")
    p.add_argument("--report", action="store_true", help="only the table and curves of what has run")
    p.add_argument("--mean-from", type=int, default=None, help="also the mean success over each run's evaluations "
                   "from this frame count to --frames (steadier than one evaluation)")
    p.add_argument("--versus", default=None, help="another study's record (other options): its cells join the "
                   "report as '<method> @ <name>', each method paired with its own cells there")
    p.add_argument("--throughput", action="store_true", help="only the collector throughput")
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2, 4])
    p.add_argument("--steps", type=int, default=400, help="--throughput: agent steps timed per worker count")
    p.add_argument("--with-policy", action="store_true", help="--throughput: act with the DrQ-v2 policy")
    p.add_argument("--keep-going", action="store_true", help="go on after a failed run")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.versus and not Path(args.versus).is_dir():
        raise SystemExit(f"--versus {args.versus}: no such folder (another study's --results record)")
    if args.mean_from is not None and not 0 <= args.mean_from <= args.frames:
        raise SystemExit(f"--mean-from {args.mean_from}: must lie in [0, --frames={args.frames}]")
    if args.throughput:
        return throughput(args)
    if not args.report:
        run_all(args)
    return report(args)


if __name__ == "__main__":
    main()

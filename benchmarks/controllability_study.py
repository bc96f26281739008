"""Why CoCo does or does not beat the baseline: a study of the knobs issue 4 names.

    python benchmarks/controllability_study.py                 # every study, seed 0
    python benchmarks/controllability_study.py --seeds 0 1 2 --studies warmstart
    python benchmarks/controllability_study.py --list

The controllability benchmark trains every objective from scratch. The paper instead
fine-tunes a pretrained world model with CoCo, and from scratch our CoCo models learn to
copy the current frame under every action. Each study here is a set of runs that share the
data, the tokenizer and the seed; a run may start from another run's checkpoint
(``init=``), which is how the warm start is measured: a baseline is pretrained for
``--steps`` steps, then continued for ``--steps`` more with either the plain loss (the
control: the same total compute) or a CoCo variant.

Prints one table per study and writes ``<out>/study.json`` and ``<out>/study.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from coco_rl.training import parse_overrides, run

COLUMNS = ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "DE", "PSNR")

# name -> (runs); a run is (label, init-from label or None, overrides)
STUDIES = {
    "warmstart": [
        ("pretrain: baseline", None, ["loss=baseline"]),
        ("+ baseline", "pretrain: baseline", ["loss=baseline"]),
        ("+ coco", "pretrain: baseline", ["loss=coco"]),
        ("+ coco, ramp", "pretrain: baseline", ["loss=coco", "cf_warmup=400"]),
    ],
    "cycle": [
        # the cycle term starts from the model's own rollout endpoint: while that rollout is
        # wrong (a copy of s_t), "inverse action from the copy -> s_t" teaches turns to copy
        ("+ coco, lambda_cyc=0", "pretrain: baseline", ["loss=coco", "lambda_cyc=0"]),
        ("+ coco, cycle from the true frame", "pretrain: baseline", ["loss=coco", "cycle_context=true"]),
        ("coco, cycle from the true frame", None, ["loss=coco", "cycle_context=true"]),
        ("+ coco, lambda_cyc=0, cf_fraction=0.25", "pretrain: baseline", ["loss=coco", "lambda_cyc=0", "cf_fraction=0.25"]),
    ],
    "strong": [
        # the same comparison one stage later, from the (much better) 1,600-step baseline
        ("++ baseline", "+ baseline", ["loss=baseline"]),
        ("++ coco", "+ baseline", ["loss=coco"]),
        ("++ coco, lambda_cyc=0", "+ baseline", ["loss=coco", "lambda_cyc=0"]),
    ],
    "weights": [
        ("coco, lambda_zero=0.25", None, ["loss=coco", "lambda_zero=0.25"]),
        ("coco, lambda_cyc=0.25", None, ["loss=coco", "lambda_cyc=0.25"]),
        ("coco, ramp 400", None, ["loss=coco", "cf_warmup=400"]),
        ("coco, cf_fraction=0.25", None, ["loss=coco", "cf_fraction=0.25"]),
    ],
    "policy": [
        ("baseline, uniform policy", None, ["loss=baseline", "policy=uniform"]),
        ("coco, uniform policy", None, ["loss=coco", "policy=uniform"]),
    ],
    "horizon": [
        ("baseline, K=2", None, ["loss=baseline", "horizon=2"]),
        ("coco, K=2", None, ["loss=coco", "horizon=2"]),
        ("baseline, 2 context frames", None, ["loss=baseline", "context_frames=2"]),
        ("coco, 2 context frames", None, ["loss=coco", "context_frames=2"]),
    ],
}


def fmt(values):
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def _slug(label: str) -> str:
    # "+ x" (warm-started) and "x" (from scratch) must not share a folder
    return "".join(ch if ch.isalnum() else "_" for ch in label.replace("+", "plus")).strip("_")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--studies", nargs="+", default=list(STUDIES), choices=list(STUDIES))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--steps", type=int, default=800, help="steps per run (a warm-started run adds this many)")
    parser.add_argument("--final-eval-states", type=int, default=600)
    parser.add_argument("--tokenizer-steps", type=int, default=1000)
    parser.add_argument("--out", default="outputs/controllability_study")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--only", nargs="+", default=None, metavar="LABEL", help="run only the runs with these labels")
    parser.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                        help="print one table from the study.json of these output folders (e.g. one per seed) and exit")
    parser.add_argument("--list", action="store_true", help="print the studies and exit")
    parser.add_argument("extra", nargs="*", help="more key=value options for every run")
    args = parser.parse_args()
    if args.list:
        for name, runs in STUDIES.items():
            print(name)
            for label, init, opts in runs:
                print(f"  {label:<32} {' '.join(opts)}" + (f"  (from '{init}')" if init else ""))
        return
    if args.merge:
        merged: dict[str, dict[str, list[dict]]] = {}
        for folder in args.merge:
            for study, runs in json.loads((Path(folder) / "study.json").read_text())["results"].items():
                for label, rows in runs.items():
                    merged.setdefault(study, {}).setdefault(label, []).extend(rows)
        print(_tables(merged, [s for s in STUDIES if s in merged]))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        print(f"plot: {_plot_paired(merged, out / 'study_paired.png')}")
        return
    out = Path(args.out)
    common = ["preset=cpu", "data=small", f"data_dir={args.data_dir}", f"steps={args.steps}",
              f"final_eval_states={args.final_eval_states}", "eval_every=0",
              f"tokenizer_steps={args.tokenizer_steps}", "progress=false", *args.extra]
    results: dict[str, dict[str, list[dict]]] = {}
    done_path = out / "study.json"
    if done_path.exists():  # a rerun picks up where an interrupted one stopped
        results = json.loads(done_path.read_text())["results"]
    tokenizer = out / "tokenizer"
    start = time.perf_counter()
    for seed in args.seeds:
        for study in args.studies:
            for label, init, opts in STUDIES[study]:
                if args.only and label not in args.only:
                    continue
                runs = results.setdefault(study, {}).setdefault(label, [])
                if any(r.get("seed") == seed for r in runs):
                    continue
                run_out = out / f"seed{seed}" / _slug(label)
                extra = [*common, *opts, f"seed={seed}", f"out={run_out}"]
                if init:
                    extra.append(f"init={out / f'seed{seed}' / _slug(init) / 'checkpoint'}")
                elif (tokenizer / "config.json").exists():
                    extra.append(f"tokenizer={tokenizer}")
                t0 = time.perf_counter()
                res = run(parse_overrides(extra))
                if not (tokenizer / "config.json").exists():
                    # the first run's tokenizer is shared by all others (same frames for every policy)
                    import shutil
                    shutil.copytree(run_out / "tokenizer", tokenizer)
                runs.append({"seed": seed, **{c: res["final"][c] for c in COLUMNS}, "seconds": time.perf_counter() - t0})
                print(f"[{time.perf_counter() - start:6.0f}s] {study}/{label} seed {seed}: "
                      + " ".join(f"{c}={res['final'][c]:.3f}" for c in COLUMNS)
                      + f" ({time.perf_counter() - t0:.0f}s)", flush=True)
                out.mkdir(parents=True, exist_ok=True)
                tmp = out / ".study.json.tmp"
                tmp.write_text(json.dumps({"steps": args.steps, "results": results}, indent=2))
                tmp.replace(done_path)
    table = _tables(results, args.studies)
    print(f"\n{args.steps} steps per run\n{table}")
    (out / "study.md").write_text(table)
    _plot_paired(results, out / "study_paired.png")


def _paired(results: dict) -> dict[str, list[tuple[dict, dict]]]:
    """Warm-started runs with their control of the same seed: ``{label: [(run, control), ...]}``."""
    flat = {label: runs for study in results.values() for label, runs in study.items()}
    controls = {"+ ": "+ baseline", "++ ": "++ baseline"}
    out = {}
    for label, runs in flat.items():
        prefix = "++ " if label.startswith("++ ") else "+ " if label.startswith("+ ") else None
        if prefix is None or label == controls[prefix] or controls[prefix] not in flat:
            continue
        base = {r["seed"]: r for r in flat[controls[prefix]]}
        pairs = [(r, base[r["seed"]]) for r in runs if r["seed"] in base]
        if pairs:
            out[label] = pairs
    return out


def _plot_paired(results: dict, path: Path):
    """Bars of the mean paired ΔARC_ref, ΔARC_inv and ΔPSNR of every warm-started run (one dot per seed)."""
    from coco_rl.viz import _pyplot, save_figure

    paired = _paired(results)
    if not paired:
        return None
    plt = _pyplot()
    keys = ("ARC_ref", "ARC_inv", "PSNR")
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 0.5 * len(paired) + 1.5), sharey=True)
    labels = list(paired)
    for ax, key in zip(axes, keys):
        diffs = [[r[key] - b[key] for r, b in paired[label]] for label in labels]
        ax.barh(range(len(labels)), [statistics.mean(d) for d in diffs], color="#4a90d9")
        for i, d in enumerate(diffs):
            ax.plot(d, [i] * len(d), "k.", markersize=4)
        ax.axvline(0, color="grey", linewidth=0.8)
        ax.set_title(f"Δ{key} vs control (same seed)", fontsize=9)
    axes[0].set_yticks(range(len(labels)))
    axes[0].set_yticklabels(labels, fontsize=8)
    fig.suptitle("fine-tuning a pretrained baseline: counterfactual objective minus plain loss", fontsize=9)
    return save_figure(fig, path)


def _tables(results: dict, studies) -> str:
    lines = []
    for study in studies:
        lines += [f"### {study}", "", "| run | seeds | " + " | ".join(COLUMNS) + " |", "|" + "---|" * (len(COLUMNS) + 2)]
        for label, runs in results.get(study, {}).items():
            if runs:
                seeds = ",".join(str(r["seed"]) for r in runs)
                lines.append(f"| {label} | {seeds} | " + " | ".join(fmt([r[c] for r in runs]) for c in COLUMNS) + " |")
        lines.append("")
    # warm-started runs against their control (same seed, same compute, no counterfactual terms)
    paired = ["### paired differences: each warm-started run minus its control of the same seed", "",
              "| run | control | seeds | " + " | ".join(f"Δ{c}" for c in COLUMNS) + " | DE change |",
              "|" + "---|" * (len(COLUMNS) + 4)]
    for label, pairs in _paired({s: results.get(s, {}) for s in studies}).items():
        control = "++ baseline" if label.startswith("++ ") else "+ baseline"
        cells = [fmt([r[c] - b[c] for r, b in pairs]) for c in COLUMNS]
        de = statistics.mean(r["DE"] / b["DE"] - 1 for r, b in pairs)
        paired.append(f"| {label} | {control} | {','.join(str(r['seed']) for r, _ in pairs)} | "
                      + " | ".join(cells) + f" | {100 * de:+.0f}% |")
    if len(paired) > 4:
        lines += paired + [""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()

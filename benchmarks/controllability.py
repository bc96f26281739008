"""Controllability benchmark: baseline vs MSC2 vs ASC2 vs CoCo on Mini-SSMB.

    python benchmarks/controllability.py                       # CPU budget (< 1 hour on 2 cores)
    python benchmarks/controllability.py --budget full --device cuda
    python benchmarks/controllability.py --losses baseline coco --seeds 0 1 2 --steps 800

Every loss is trained with the same data, tokenizer, step budget and seeds (one tokenizer
is trained first and shared, so the comparison isolates the world-model objective), then
evaluated on the same test states. Prints the paper-style table (mean ± std over seeds)
and writes ``<out>/results.json``, ``<out>/table.md`` and ``<out>/comparison.png``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from coco_rl.training import run
from coco_rl.cli import apply_overrides, set_options, split_pairs
from coco_rl.training.config import DERIVED, PRESETS

COLUMNS = ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "DE", "DE_mse", "PSNR", "SSIM")
BUDGETS = {
    # steps per run, test states in the final evaluation, dataset
    "cpu": {"steps": 800, "eval.final_states": 600, "data.name": "small", "preset": "cpu", "tokenizer.steps": 1000},
    "full": {"steps": 50_000, "eval.final_states": 0, "data.name": "full", "preset": "full", "tokenizer.steps": 20_000},
}


def fmt(values):
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="cpu")
    parser.add_argument("--losses", nargs="+", default=["baseline", "msc2", "asc2", "coco"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=None, help="override the budget's steps per run")
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default="outputs/controllability")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("extra", nargs="*", help="more key=value options for every run (e.g. loss.lambda_zero=2)")
    args = parser.parse_args()
    budget = dict(BUDGETS[args.budget])
    if args.steps is not None:
        budget["steps"] = args.steps
    out = Path(args.out)
    common = PRESETS[budget["preset"]]()
    common = set_options(common, {**{k: v for k, v in budget.items() if k != "preset"}, "data.dir": args.data_dir,
                                  "eval.every": 0, "progress": False})
    pairs = split_pairs(args.extra)
    if any(k == "preset" for k, _ in pairs):
        raise SystemExit("pick the preset with --budget, not preset=")
    common = apply_overrides(common, pairs, fixed=DERIVED)
    if args.device:
        common = set_options(common, {"device": args.device})
    results: dict[str, list[dict]] = {loss: [] for loss in args.losses}
    tokenizer = ""
    start = time.perf_counter()
    for seed in args.seeds:
        for loss in args.losses:
            run_out = out / f"{loss}_seed{seed}"
            cfg = set_options(common, {"loss.kind": loss, "seed": seed, "out": str(run_out), "tokenizer.init": tokenizer})
            t0 = time.perf_counter()
            res = run(cfg)
            if not tokenizer:
                tokenizer = str(run_out / "tokenizer")
            results[loss].append(res["final"])
            print(f"[{time.perf_counter() - start:6.0f}s] {loss:<9} seed {seed}: "
                  + " ".join(f"{c}={res['final'][c]:.3f}" for c in COLUMNS) + f" ({time.perf_counter() - t0:.0f}s)", flush=True)
    header = "| model | " + " | ".join(COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(COLUMNS) + 1)]
    for loss, runs in results.items():
        lines.append(f"| {loss} | " + " | ".join(fmt([r[c] for r in runs]) for c in COLUMNS) + " |")
    base = results.get("baseline")
    if base and "coco" in results:
        de_b = statistics.mean(r["DE"] for r in base)
        de_c = statistics.mean(r["DE"] for r in results["coco"])
        lines.append("")
        lines.append(f"CoCo vs baseline: DE {100 * (de_c - de_b) / de_b:+.1f}%, "
                     f"ARC_ref {statistics.mean(r['ARC_ref'] for r in results['coco']) - statistics.mean(r['ARC_ref'] for r in base):+.3f}, "
                     f"ARC_inv {statistics.mean(r['ARC_inv'] for r in results['coco']) - statistics.mean(r['ARC_inv'] for r in base):+.3f}, "
                     f"PSNR {statistics.mean(r['PSNR'] for r in results['coco']) - statistics.mean(r['PSNR'] for r in base):+.2f} dB")
    table = "\n".join(lines)
    print(f"\nMini-SSMB, budget {args.budget} ({budget['steps']} steps/run), seeds {args.seeds}, "
          f"{time.perf_counter() - start:.0f}s in all\n{table}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"budget": budget, "seeds": args.seeds, "results": results}, indent=2))
    (out / "table.md").write_text(table + "\n")
    _plot(results, out / "comparison.png")


def _plot(results, path):
    from coco_rl.viz import _pyplot, save_figure

    plt = _pyplot()
    keys = ("ARC_ref", "ARC_inv", "DE", "PSNR")
    fig, axes = plt.subplots(1, len(keys), figsize=(12, 3))
    names = list(results)
    for ax, key in zip(axes, keys):
        means = [statistics.mean(r[key] for r in results[n]) for n in names]
        errs = [statistics.stdev(r[key] for r in results[n]) if len(results[n]) > 1 else 0 for n in names]
        ax.bar(names, means, yerr=errs, capsize=3, color=["#888", "#4a90d9", "#e0a030", "#3aa35a"][: len(names)])
        ax.set_title(key)
        ax.tick_params(axis="x", labelsize=8)
    save_figure(fig, path)


if __name__ == "__main__":
    main()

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

Every row of ``study.json`` stores the full option set of its run (the ``TrainConfig``
fields, plus the label it started from). A rerun into the same ``--out`` reuses a row only
when its options equal the ones asked for, and ``--merge`` refuses folders whose rows
disagree: both stop with an error naming the differing options. Rows of different runs must
agree on every option neither run sets itself (steps, evaluation states, tokenizer steps,
...); :data:`LOCATION_KEYS` (where files live) are not compared.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path

from coco_rl.io import differing_options as _differing, label_slug
from coco_rl.training import TrainConfig, run
from coco_rl.cli import apply_overrides, flatten, set_options, split_pairs
from coco_rl.training.config import DERIVED, recorded_options

COLUMNS = ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "DE", "PSNR")

# name -> (runs); a run is (label, init-from label or None, the TrainConfig options it sets, dotted)
STUDIES = {
    "warmstart": [
        ("pretrain: baseline", None, {"loss.kind": "baseline"}),
        ("+ baseline", "pretrain: baseline", {"loss.kind": "baseline"}),
        ("+ coco", "pretrain: baseline", {"loss.kind": "coco"}),
        ("+ coco, ramp", "pretrain: baseline", {"loss.kind": "coco", "loss.cf_warmup": 400}),
    ],
    "cycle": [
        # the cycle term starts from the model's own rollout endpoint: while that rollout is
        # wrong (a copy of s_t), "inverse action from the copy -> s_t" teaches turns to copy
        ("+ coco, lambda_cyc=0", "pretrain: baseline", {"loss.kind": "coco", "loss.lambda_cyc": 0.0}),
        ("+ coco, cycle from the true frame", "pretrain: baseline", {"loss.kind": "coco", "loss.cycle_context": "true"}),
        ("coco, cycle from the true frame", None, {"loss.kind": "coco", "loss.cycle_context": "true"}),
        ("+ coco, lambda_cyc=0, cf_fraction=0.25", "pretrain: baseline", {"loss.kind": "coco", "loss.lambda_cyc": 0.0, "loss.cf_fraction": 0.25}),
    ],
    "strong": [
        # the same comparison one stage later, from the (much better) 1,600-step baseline
        ("++ baseline", "+ baseline", {"loss.kind": "baseline"}),
        ("++ coco", "+ baseline", {"loss.kind": "coco"}),
        ("++ coco, lambda_cyc=0", "+ baseline", {"loss.kind": "coco", "loss.lambda_cyc": 0.0}),
    ],
    "weights": [
        ("coco, lambda_zero=0.25", None, {"loss.kind": "coco", "loss.lambda_zero": 0.25}),
        ("coco, lambda_cyc=0.25", None, {"loss.kind": "coco", "loss.lambda_cyc": 0.25}),
        ("coco, ramp 400", None, {"loss.kind": "coco", "loss.cf_warmup": 400}),
        ("coco, cf_fraction=0.25", None, {"loss.kind": "coco", "loss.cf_fraction": 0.25}),
    ],
    "data.policy": [
        ("baseline, uniform policy", None, {"loss.kind": "baseline", "data.policy": "uniform"}),
        ("coco, uniform policy", None, {"loss.kind": "coco", "data.policy": "uniform"}),
    ],
    "horizon": [
        ("baseline, K=2", None, {"loss.kind": "baseline", "horizon": 2}),
        ("coco, K=2", None, {"loss.kind": "coco", "horizon": 2}),
        ("baseline, 2 context frames", None, {"loss.kind": "baseline", "model.context_frames": 2}),
        ("coco, 2 context frames", None, {"loss.kind": "coco", "model.context_frames": 2}),
    ],
}


def fmt(values):
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def _slug(label: str) -> str:
    # "+ x" (warm-started) and "x" (from scratch) must not share a folder
    return label_slug(label.replace("+", "plus"))


LOCATION_KEYS = ("out", "data.dir", "tokenizer.init", "init", "progress", "resume")
"""``TrainConfig`` fields that say where files live, not what is trained: never compared
(``init`` is compared as the label of the run it starts from, ``row["options"]["from"]``)."""


def run_config(common: dict, extra: list[str], overrides: dict, seed: int, out: Path) -> TrainConfig:
    """The ``TrainConfig`` of one run: the CPU preset, the study's ``common`` fields, the
    command line's ``key=value`` ``extra`` options, then the run's own ``overrides``."""
    cfg = set_options(TrainConfig.cpu(), common)
    pairs = split_pairs(extra)
    if any(k == "preset" for k, _ in pairs):
        raise ValueError("the study runs the cpu preset; set its fields one by one instead of preset=")
    cfg = apply_overrides(cfg, pairs, fixed=DERIVED)
    return set_options(cfg, {**overrides, "seed": seed, "out": str(out)})


def row_options(cfg: TrainConfig, init_label: str | None) -> dict:
    """The full option set recorded with a row: every ``TrainConfig`` option (dotted) and the
    label of the run it was initialised from."""
    return {**flatten(cfg), "from": init_label}


def differing_options(a: dict, b: dict, ignore=()) -> dict[str, tuple]:
    """``{key: (a's value, b's value)}`` for every option other than ``ignore`` and
    :data:`LOCATION_KEYS` where the two option sets disagree (a missing key reads ``None``)."""
    return _differing(_options(a), _options(b), ignore=(*ignore, *LOCATION_KEYS, "seed"))


def _options(row: dict) -> dict:
    """A row's options, dotted (rows recorded before the config was composed hold the flat names)."""
    return {**recorded_options({k: v for k, v in row.items() if k != "from"}), **({"from": row["from"]} if "from" in row else {})}


def _own_keys(label: str) -> set[str]:
    """The options a run sets itself (its overrides and where it starts from)."""
    for runs in STUDIES.values():
        for name, _, overrides in runs:
            if name == label:
                return set(overrides) | {"from"}
    return {"from"}


def check_rows(rows: list[tuple[str, str, dict]]) -> None:
    """Refuse rows that cannot share a table: ``rows`` is ``[(where, label, row)]``.

    Rows of one label must have equal options (seeds aside); rows of two labels must agree on
    every option neither label sets itself. Raises ``ValueError`` naming the differing options."""
    for i, (where_a, label_a, a) in enumerate(rows):
        if "options" not in a:
            raise ValueError(f"{where_a}: row {label_a!r} seed {a.get('seed')} records no options (written before rows "
                             "stored them); rerun it into a fresh --out")
        for where_b, label_b, b in rows[:i]:
            ignore = () if label_a == label_b else _own_keys(label_a) | _own_keys(label_b)
            diff = differing_options(a["options"], b["options"], ignore)
            if diff:
                detail = ", ".join(f"{k}={va!r} vs {k}={vb!r}" for k, (va, vb) in diff.items())
                raise ValueError(f"cannot mix {label_a!r} seed {a['seed']} ({where_a}) with {label_b!r} seed "
                                 f"{b['seed']} ({where_b}): {detail}")


def find_row(runs: list[dict], seed: int, options: dict, where: str, label: str) -> dict | None:
    """The row of ``seed`` to reuse (its options equal ``options``), ``None`` when the seed
    has none; a row of ``seed`` with other options raises ``ValueError`` naming them."""
    for row in runs:
        if row.get("seed") != seed:
            continue
        if "options" not in row:
            raise ValueError(f"{where}: row {label!r} seed {seed} records no options (written before rows stored "
                             "them); rerun it into a fresh --out")
        diff = differing_options(row["options"], options)
        if diff:
            detail = ", ".join(f"{k}={old!r} (now {k}={new!r})" for k, (old, new) in diff.items())
            raise ValueError(f"{where}: row {label!r} seed {seed} was run with other options: {detail}; "
                             "rerun with those options, pick another --out, or delete the row")
        return row
    return None


def merge_results(folders: dict[str, dict]) -> dict[str, dict[str, list[dict]]]:
    """``{folder: study.json's results}`` -> one ``{study: {label: rows}}``, after
    :func:`check_rows` over every row of every folder (a seed present twice is an error too)."""
    merged: dict[str, dict[str, list[dict]]] = {}
    tagged = []
    for folder, results in folders.items():
        for study, runs in results.items():
            for label, rows in runs.items():
                for row in rows:
                    tagged.append((folder, label, row))
                    have = merged.setdefault(study, {}).setdefault(label, [])
                    if any(r["seed"] == row["seed"] for r in have):
                        raise ValueError(f"{folder}: {study}/{label!r} seed {row['seed']} is in another folder too")
                    have.append(row)
    check_rows(tagged)
    return merged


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
                print(f"  {label:<32} {' '.join(f'{k}={v}' for k, v in opts.items())}" + (f"  (from '{init}')" if init else ""))
        return
    if args.merge:
        merged = merge_results({folder: json.loads((Path(folder) / "study.json").read_text())["results"]
                                for folder in args.merge})
        print(_tables(merged, [s for s in STUDIES if s in merged]))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        print(f"plot: {_plot_paired(merged, out / 'study_paired.png')}")
        return
    out = Path(args.out)
    common = {"preset": "cpu", "data.name": "small", "data.dir": args.data_dir, "steps": args.steps,
              "eval.final_states": args.final_eval_states, "eval.every": 0, "tokenizer.steps": args.tokenizer_steps,
              "progress": False}
    results: dict[str, dict[str, list[dict]]] = {}
    done_path = out / "study.json"
    if done_path.exists():  # a rerun picks up where an interrupted one stopped
        results = json.loads(done_path.read_text())["results"]
    tokenizer = out / "tokenizer"
    start = time.perf_counter()
    for seed in args.seeds:
        for study in args.studies:
            for label, init, overrides in STUDIES[study]:
                if args.only and label not in args.only:
                    continue
                runs = results.setdefault(study, {}).setdefault(label, [])
                run_out = out / f"seed{seed}" / _slug(label)
                cfg = run_config(common, args.extra, overrides, seed, run_out)
                options = row_options(cfg, init)
                if find_row(runs, seed, options, str(done_path), label) is not None:
                    continue
                # the new row must be able to share the tables with every row already there
                check_rows([(str(done_path), name, row) for rows in results.values() for name, rs in rows.items()
                            for row in rs] + [("this run", label, {"seed": seed, "options": options})])
                if init:
                    cfg = set_options(cfg, {"init": str(out / f"seed{seed}" / _slug(init) / "checkpoint")})
                elif (tokenizer / "config.json").exists():
                    cfg = set_options(cfg, {"tokenizer.init": str(tokenizer)})
                t0 = time.perf_counter()
                res = run(cfg)
                if not (tokenizer / "config.json").exists():
                    # the first run's tokenizer is shared by all others (same frames for every policy)
                    shutil.copytree(run_out / "tokenizer", tokenizer)
                runs.append({"seed": seed, **{c: res["final"][c] for c in COLUMNS}, "seconds": time.perf_counter() - t0,
                             "options": options})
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

"""The paired report of a study (``python benchmarks/study.py report <study>``).

Per run: the mean over seeds of each value with its 95% t-interval. Per comparison (a run
against its control, or the study's ``pairs``, or each run against its cells in the study
named by ``versus``): the mean paired difference over the seeds both ran (same seed: same
data, initialisation and episodes) with its 95% t-interval, marked "not significant" where
the interval holds 0 (:func:`coco_rl.evaluation.stats.paired_difference`). The plot shows
each difference with its interval, one dot per seed, grey where not significant; a recipe
with learning curves (MBPO's success over frames) also gets ``<stem>_curves.png``.

Writes ``<out>/<stem>.md``, ``<stem>.json`` and ``<stem>.png``; the stem is the study's name
(with ``_<evaluation file's stem>`` for ``--evaluation``).
"""

from __future__ import annotations

from pathlib import Path

from coco_rl.evaluation.stats import format_difference, mean_interval, paired_difference
from coco_rl.io import atomic_file, read_json, write_json

__all__ = ["collect", "summarise", "tables", "plot", "curves", "report"]


def _evaluation(runner, cell, name: str) -> dict | None:
    """The ``metrics`` of the evaluation file ``name`` beside the cell's record (under
    ``--out``, else a ``--results`` folder), e.g. ``recipes/eval_worldmodel.py``'s ``metrics.json``."""
    for folder in (runner.out_folder(cell), *(Path(root) / cell.folder for root in runner.results)):
        path = folder / name
        if path.is_file():
            table = read_json(path, error=SystemExit, what=f"run {cell.label!r} seed {cell.seed}'s {name}")
            if "metrics" not in table:
                raise SystemExit(f"{path}: not an evaluation's metrics.json (no 'metrics' entry)")
            return table["metrics"]
    return None


def collect(runner, todo, spec: dict, suffix: str = "") -> list[dict]:
    """A row per finished cell of ``todo``: ``task``, ``label`` (plus ``suffix``), ``seed``, ``values``."""
    rows = []
    for cell in todo:
        try:
            runner.want(cell)
        except SystemExit as err:  # e.g. a model not trained yet: nothing of it to report
            print(f"{err}: left out")
            continue
        record = runner.done(cell)
        if record is None:
            continue
        table = None
        if spec.get("evaluation_file"):
            table = _evaluation(runner, cell, spec["evaluation_file"])
            if table is None:
                print(f"run {cell.label!r} seed {cell.seed}: finished, but no {spec['evaluation_file']} beside it")
                continue
        values = runner.recipe.values(record["metrics"], runner.want(cell), {**spec, "evaluation": table})
        rows.append({"task": cell.task, "label": cell.label + suffix, "seed": cell.seed, "values": values,
                     "curve": runner.recipe.curve(record["metrics"])})
    return rows


def _columns(rows: list[dict]) -> list[str]:
    """The values every row has (the per-action ARC exists on Mini-SSMB only), in first-seen order."""
    names = list(dict.fromkeys(k for r in rows for k in r["values"]))
    return [k for k in names if all(k in r["values"] for r in rows)]


def _by(rows: list[dict]) -> dict[tuple, dict[int, dict]]:
    out: dict[tuple, dict[int, dict]] = {}
    for r in rows:
        out.setdefault((r["task"], r["label"]), {})[r["seed"]] = r["values"]
    return out


def summarise(rows: list[dict], comparisons: list[tuple[str, str]], normalise: str | None = None) -> dict:
    """``table``: per (task, run, column) the mean and 95% t-interval over seeds;
    ``paired``: per (task, run, reference, column) the paired difference (two seeds at least);
    ``normalised``: with ``normalise`` (a run's label), per (task, run) the ratio of the first
    column's means over the seeds both ran (a per-seed ratio breaks at 0)."""
    columns, by = _columns(rows), _by(rows)
    table, paired, normalised = [], [], []
    for (task, label), seeds in by.items():
        for col in columns:
            per = {s: v[col] for s, v in sorted(seeds.items()) if v[col] is not None}
            if per:
                table.append({"task": task, "label": label, "column": col, **mean_interval(list(per.values())),
                              "per_seed": per})
    tasks = list(dict.fromkeys(task for task, _ in by))
    for task in tasks:
        for a, b in comparisons:
            x, y = by.get((task, a), {}), by.get((task, b), {})
            for col in columns:
                common = [s for s in sorted(set(x) & set(y)) if x[s][col] is not None and y[s][col] is not None]
                if len(common) >= 2:
                    d = paired_difference([x[s][col] for s in common], [y[s][col] for s in common])
                    paired.append({"task": task, "a": a, "b": b, "column": col, "seeds": common, **d,
                                   "per_seed": {s: x[s][col] - y[s][col] for s in common}})
        ref = by.get((task, normalise), {})
        for (t, label), seeds in by.items():
            common = sorted(set(seeds) & set(ref)) if t == task and columns else []
            base = sum(ref[s][columns[0]] for s in common) if common else 0
            if base:
                normalised.append({"task": task, "label": label, "column": columns[0], "by": normalise, "seeds": common,
                                   "ratio": sum(seeds[s][columns[0]] for s in common) / base})
    return {"columns": columns, "table": table, "paired": paired, "normalised": normalised}


def _interval(r: dict, bounds) -> str:
    if r["low"] is None:
        return f"{r['mean']:.3f} (n=1)"
    low, high = r["low"], r["high"]
    if bounds:  # a rate's interval: the part of it worth printing
        low, high = max(bounds[0], low), min(bounds[1], high)
    return f"{r['mean']:.3f} [{low:.3f}, {high:.3f}]"


def tables(title: str, summary: dict, bounds=None) -> str:
    """The markdown of a summary: one table of the runs, one of the paired differences."""
    cols = summary["columns"]
    multi = len({r["task"] for r in summary["table"]}) > 1 or any(r["task"] for r in summary["table"])
    lead = "| task " if multi else ""
    cells = {(r["task"], r["label"], r["column"]): r for r in summary["table"]}
    lines = [f"### {title}", "", "Per run, mean over seeds [95% t-interval]:", "",
             lead + "| run | seeds | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 2 + bool(multi))]
    keys = list(dict.fromkeys((r["task"], r["label"]) for r in summary["table"]))
    tasks = list(dict.fromkeys(task for task, _ in keys))
    for task, label in sorted(keys, key=lambda k: tasks.index(k[0])):  # task by task, runs in their order
        got = [cells.get((task, label, c)) for c in cols]
        seeds = sorted({s for r in got if r for s in r["per_seed"]})
        lines.append((f"| {task} " if multi else "") + f"| {label} | {','.join(map(str, seeds))} | "
                     + " | ".join(_interval(r, bounds) if r else "" for r in got) + " |")
    pairs = {(r["task"], r["a"], r["b"]): {} for r in summary["paired"]}
    for r in summary["paired"]:
        pairs[(r["task"], r["a"], r["b"])][r["column"]] = r
    lines += ["", "Paired differences (run − reference, same seed), mean [95% t-interval]:", "",
              lead + "| run − reference | seeds | " + " | ".join(f"Δ{c}" for c in cols) + " |",
              "|" + "---|" * (len(cols) + 2 + bool(multi))]
    for (task, a, b), got in pairs.items():
        seeds = sorted({s for r in got.values() for s in r["seeds"]})
        lines.append((f"| {task} " if multi else "") + f"| {a} − {b} | {','.join(map(str, seeds))} | "
                     + " | ".join(format_difference(got[c]) if c in got else "" for c in cols) + " |")
    if summary.get("normalised"):
        first = summary["normalised"][0]
        lines += ["", f"{first['column']} relative to the {first['by']}'s (ratio of the means over the seeds both ran):", "",
                  lead + "| run | seeds | ratio |", "|" + "---|" * (3 + bool(multi))]
        lines += [(f"| {r['task']} " if multi else "") + f"| {r['label']} | {','.join(map(str, r['seeds']))} | "
                  f"{r['ratio']:.3f} |" for r in summary["normalised"]]
    return "\n".join(lines) + "\n"


def plot(title: str, summary: dict, path: Path, columns=None):
    """Each paired difference with its interval (one dot per seed; grey: not significant)."""
    from coco_rl.viz import _pyplot, save_figure

    paired = {r["column"] for r in summary["paired"]}
    # the definition's columns where this report has them, else every column
    keys = [c for c in columns or () if c in paired] or [c for c in summary["columns"] if c in paired]
    rows = list(dict.fromkeys((r["task"], r["a"], r["b"]) for r in summary["paired"]))
    if not keys or not rows:
        return None
    found = {(r["task"], r["a"], r["b"], r["column"]): r for r in summary["paired"]}
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 0.6 * len(rows) + 1.6), sharey=True, squeeze=False)
    for ax, key in zip(axes[0], keys):
        for i, row in enumerate(rows):
            r = found.get((*row, key))
            if r is None:
                continue
            ax.errorbar(r["mean"], i, xerr=[[r["mean"] - r["low"]], [r["high"] - r["mean"]]], fmt="o",
                        color="#1f77b4" if r["significant"] else "grey", capsize=3)
            ax.plot(list(r["per_seed"].values()), [i] * len(r["per_seed"]), "k.", markersize=3)
        ax.axvline(0, color="grey", linewidth=0.8)
        ax.locator_params(axis="x", nbins=4)  # small ranges otherwise print overlapping 4-decimal ticks
        ax.tick_params(axis="x", labelsize=7)
        ax.set_title(f"Δ{key}", fontsize=9)
    axes[0][0].invert_yaxis()  # the first comparison on top, as in the table
    axes[0][0].set_yticks(range(len(rows)))
    axes[0][0].set_yticklabels([(f"{t}: " if t else "") + f"{a} − {b}" for t, a, b in rows], fontsize=8)
    fig.suptitle(f"{title}: run minus reference, same seed (95% t-interval; grey: not significant)", fontsize=9)
    return save_figure(fig, path)


def curves(title: str, rows: list[dict], path: Path, ylabel: str = "success rate"):
    """Each run's mean curve over seeds with its 95% t-interval (clipped to [0, 1]), a panel
    per task; a run of another study (``<label> @ <study>``) dashed. At each x a seed counts
    once it got there, with its last point at or before x."""
    from coco_rl.viz import _pyplot, save_figure

    rows = [r for r in rows if r.get("curve")]
    if not rows:
        return None
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for label in dict.fromkeys(r["label"] for r in rows if r["task"] == task):
            runs = [r["curve"] for r in rows if r["task"] == task and r["label"] == label]
            grid = sorted({x for run in runs for x, _ in run})
            stats = [mean_interval([[y for x, y in run if x <= at][-1] for run in runs if run[-1][0] >= at]
                                   or [float("nan")]) for at in grid]
            ax.plot(grid, [s["mean"] for s in stats], label=label, linestyle="--" if " @ " in label else "-")
            if all(s["n"] >= 2 for s in stats):
                ax.fill_between(grid, [max(0.0, s["low"]) for s in stats], [min(1.0, s["high"]) for s in stats], alpha=0.2)
        ax.set_title(task or title, fontsize=9)
        ax.set_xlabel("frames")
        ax.set_ylabel(ylabel)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def report(runner, todo, args, versus=None) -> dict:
    """Collect the finished cells of ``todo`` (and of ``versus``: another study's runner and
    cells, each paired with the run of its label here), print and write the report."""
    study = runner.study
    spec = {"at": args.at or study.report.get("at"), "evaluation_file": args.evaluation,
            "mean_from": args.mean_from if args.mean_from is not None else study.report.get("mean_from")}
    frames = {c.options.get("total_frames") for c in todo}
    if spec["mean_from"] is not None and any(f is not None and not 0 <= spec["mean_from"] <= int(f) for f in frames):
        raise SystemExit(f"--mean-from {spec['mean_from']}: must lie in [0, total_frames={sorted(frames)}]")
    rows = collect(runner, todo, spec)
    comparisons = study.comparisons()
    if versus:
        theirs, their_cells = versus
        suffix = f" @ {theirs.study.name}"
        rows += collect(theirs, their_cells, spec, suffix)
        labels = dict.fromkeys(c.label for c in their_cells if c.label in study.runs)
        comparisons = comparisons + [(lb, lb + suffix) for lb in labels]
    summary = summarise(rows, comparisons, study.report.get("normalise"))
    stem = study.name + (f"_{Path(args.evaluation).stem}" if args.evaluation else "")
    title = study.name + (f", {args.evaluation}" if args.evaluation else "")
    text = tables(title, summary, getattr(runner.recipe, "bounds", None))
    print(text)
    out = Path(runner.out)
    write_json(out / f"{stem}.json", {"study": study.name, "evaluation": args.evaluation, "rows": rows, **summary},
               indent=1, default=float)
    with atomic_file(out / f"{stem}.md") as tmp:
        tmp.write_text(text)
    print(f"plot: {plot(title, summary, out / f'{stem}.png', study.report.get('plot'))}")
    drawn = curves(title, rows, out / f"{stem}_curves.png")
    if drawn:
        print(f"curves: {drawn}")
    return {"rows": rows, **summary}

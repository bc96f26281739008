"""The README's Results table and main-job table, rendered from the records committed under
``benchmarks/results/``.

    python benchmarks/report.py                    # print both tables (Markdown)
    python benchmarks/report.py --check README.md  # exit 1 naming the rows that differ

Each row is a headline figure: what it measures, the command that writes its record, and the
figure as the record holds it. Seeds are summarised as the mean and its 95% t-interval
(``coco_rl.evaluation.stats``); paired differences pair the runs of one seed; repeats of a
timing as the median and the min/max. A row whose record is absent is left out, so the table
holds no figure that a committed file does not. The README keeps the table between
``<!-- results-table -->`` and ``<!-- /results-table -->``, and the main job's table (the record
of ``python benchmarks/study.py run main_job``, the recipe with no options) between
``<!-- main-job-table -->`` and ``<!-- /main-job-table -->``; ``tests/test_report.py`` checks that
both are exactly what this script renders.

Examples:
    >>> interval_text([0.5, 0.7, 0.6], digits=3)
    '0.600 [0.352, 0.848]'
    >>> interval_text([0.0, 0.6, 0.1], digits=2, clip=(0.0, 1.0))
    '0.23 [0.00, 1.00]'
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: the repository's coco_rl

from coco_rl.evaluation.stats import format_difference, mean_interval, paired_difference  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
BEGIN, END = "<!-- results-table -->", "<!-- /results-table -->"
MAIN_BEGIN, MAIN_END = "<!-- main-job-table -->", "<!-- /main-job-table -->"
MAIN_JOB = Path("main_job") / "main_job" / "seed0" / "coco" / "record.json"
HEADER = ("| what | command | figure |", "|---|---|---|")

SEEDS = (0, 1, 2)
RECIPE_STUDY = "paired/metaworld_local50_ctx2k2_zero_dec"  # preset=metaworld's recipe, 7,000 steps
RECIPE_METHODS = {"baseline": "baseline", "CoCo": "coco__no_mirror_term"}
TASKS = {"button press": "button-press-topdown-wall", "plate-slide": "plate-slide"}


class MissingRecord(FileNotFoundError):
    """A record the row needs is not committed: the row is left out."""


@dataclass(frozen=True)
class Row:
    what: str
    command: str
    figure: Callable[[Path], str]


def load(path: Path) -> dict:
    """A JSON record; a missing file raises :class:`MissingRecord`, a corrupt one names itself."""
    if not path.is_file():
        raise MissingRecord(f"no record {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err


def interval_text(values, digits: int, clip: tuple[float, float] | None = None) -> str:
    """``mean [low, high]``: the 95% t-interval of ``values``, clipped to ``clip`` if given."""
    r = mean_interval(list(values))
    if r["low"] is None:
        raise ValueError(f"an interval needs at least 2 values, got {list(values)}")
    low, high = r["low"], r["high"]
    if clip:
        low, high = max(low, clip[0]), min(high, clip[1])
    return f"{r['mean']:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _recipe_metric(root: Path, method: str, key: str) -> list[float]:
    """The MetaWorld recipe's ``key`` per seed, mean readout (``eval_readout_mean.json``)."""
    return [load(root / RECIPE_STUDY / f"seed{s}" / method / "eval_readout_mean.json")["metrics"][key] for s in SEEDS]


def recipe_arc(root: Path) -> str:
    base, coco = (_recipe_metric(root, RECIPE_METHODS[m], "ARC_ref") for m in ("baseline", "CoCo"))
    return f"baseline {interval_text(base, 3)}, CoCo {interval_text(coco, 3)}"


def recipe_de(root: Path) -> str:
    base, coco = (_recipe_metric(root, RECIPE_METHODS[m], "DE") for m in ("baseline", "CoCo"))
    return f"baseline {interval_text(base, 3)}, CoCo {interval_text(coco, 3)}; CoCo - baseline " + format_difference(
        paired_difference(coco, base))


def _branch_scores(path: Path, labels: dict[str, str]) -> dict[str, float]:
    """``ARC_branch`` of each labelled model in a simulator-branch ``scores.json`` (the records under ``metaworld_branches/``)."""
    scores = load(path)
    by_label = {v["label"]: v["branch"]["ARC_branch"] for v in scores.values() if isinstance(v, dict) and "label" in v}
    missing = [lab for lab in labels.values() if lab not in by_label]
    if missing:
        raise ValueError(f"{path} has no rows labelled {missing} (it has {sorted(by_label)})")
    return {name: by_label[lab] for name, lab in labels.items()}


def recipe_branch(root: Path) -> str:
    path = root / "metaworld_branches" / "metaworld_local50_ctx2k2_zero_dec_7000" / "scores.json"
    base = _branch_scores(path, {s: f"d{s}, readout=mean" for s in SEEDS})
    coco = _branch_scores(path, {s: f"c{s}, readout=mean" for s in SEEDS})
    b, c = [base[s] for s in SEEDS], [coco[s] for s in SEEDS]
    return f"baseline {interval_text(b, 3)}, CoCo {interval_text(c, 3)}; CoCo - baseline " + format_difference(
        paired_difference(c, b))


def simulator_inverse(root: Path) -> str:
    scores = load(root / "simulator_inverse" / "scores.json")
    inv = [v["simulator"]["ARC_inv"] for v in scores.values()]
    ref = {round(v["simulator"]["ARC_ref"], 3) for v in scores.values()}
    return f"ARC_inv {min(inv):.2f} to {max(inv):.2f} over {len(inv)} collection settings (ARC_ref {' / '.join(f'{r:.3f}' for r in sorted(ref))})"


def _success(root: Path, folder: str, task: str, method: str) -> list[float]:
    """Success rate at the run's last evaluation (30,000 frames) per seed."""
    return [load(root / folder / TASKS[task] / method / f"seed{s}" / "metrics.json")["final"]["success_rate"]
            for s in SEEDS]


def rl_success(folder: str, task: str, methods: dict[str, str]) -> Callable[[Path], str]:
    def figure(root: Path) -> str:
        return ", ".join(f"{name} {interval_text(_success(root, folder, task, m), 2, clip=(0.0, 1.0))}"
                         for name, m in methods.items())
    return figure


def mbpo_world_models(root: Path) -> str:
    values = []
    for study in ("mbpo_detach_button_press", "mbpo_detach_plate_slide", "mbpo_recipe_button_press"):
        scores = load(root / "metaworld_branches" / study / "scores.json")
        values += [v["branch"]["ARC_branch"] for v in scores.values()
                   if isinstance(v, dict) and v.get("label", "simulator") != "simulator"]
    return f"{min(values):.3f} to {max(values):.3f} over {len(values)} world models"


def _imagination_records(root: Path) -> list[dict]:
    folder = root / "imagination"
    return [load(p) for p in sorted(folder.glob("*.json"))] if folder.is_dir() else []


def _ratio_text(rows: list[dict], key: str) -> str:
    parts = [f"{r['ratios'][key]['median']:.1f}x [{r['ratios'][key]['min']:.1f}, {r['ratios'][key]['max']:.1f}]"
             for r in rows]
    return " / ".join(parts) + " at batch " + " / ".join(str(r["batch"]) for r in rows)


def imagination_rows(root: Path) -> list[Row]:
    """Two rows per imagination record: the change of factorisation plus the cache, and the
    same factorisation (token decoding with our cache) against the peer."""
    out = []
    for rec in _imagination_records(root):
        rows = [r for r in rec["rows"] if r["what"] == "imagine" and r["ratios"].get("ours_over_peer")]
        if not rows:
            continue
        where = (f"{rec['args']['size']} preset, horizon {rec['args']['horizon']}, {rec['machine']['summary']}, "
                 f"median [min, max] of {rec['repeats']} repeats")
        command = f"`{rec['command']}`"
        out.append(Row(f"imagination frames/s, frame decoding with our KV cache / iVideoGPT's token-by-token loop "
                       f"(factorisation and cache; {where})", command,
                       lambda _root, rows=rows: _ratio_text(rows, "ours_over_peer")))
        if all(r["ratios"].get("token_over_peer") for r in rows):
            out.append(Row(f"same, one factorisation: our token decoding with its KV cache / the peer "
                           f"({rec['peer_tokens_per_frame']} tokens per frame; iVideoGPT's own future frames have 16)",
                           command, lambda _root, rows=rows: _ratio_text(rows, "token_over_peer")))
    return out


RECIPE_CMD = ("`python benchmarks/study.py run metaworld_local50_ctx2k2_zero_dec`, "
              "then `recipes/eval_worldmodel.py checkpoint=RUN readout=mean`")
MBPO_CMD = "`python benchmarks/study.py run mbpo`"
BRANCH_CMD = ("`MUJOCO_GL=egl python recipes/eval_worldmodel.py checkpoint=CKPT data=data/metaworld_explore50 "
              "simulator_branches=true max_clips=96 readout=mean`")
RL_METHODS = {"DrQ-v2": "drqv2", "MBPO-baseline": "mbpo-baseline", "MBPO-CoCo": "mbpo-coco"}

ROWS = [
    Row("MetaWorld recipe (`preset=metaworld`), delta ARC_ref, mean readout, 3 seeds", RECIPE_CMD, recipe_arc),
    Row("same, drift energy DE under the zero action (lower is stiller)", RECIPE_CMD, recipe_de),
    Row("same, branch ARC against the simulator's own futures (chance 1/3), mean readout",
        BRANCH_CMD, recipe_branch),
    Row("the true MetaWorld simulator in delta form (why ARC_inv < 0 is no flaw)",
        "`MUJOCO_GL=egl python experiments/simulator_inverse.py`", simulator_inverse),
    Row("RL success at 30,000 frames, button press, 3 seeds", MBPO_CMD, rl_success("mbpo", "button press", RL_METHODS)),
    Row("RL success at 30,000 frames, plate-slide, 3 seeds", MBPO_CMD, rl_success("mbpo", "plate-slide", RL_METHODS)),
    Row("DrQ-v2 with `agent.std_frames=5000`, success at 30,000 frames, 3 seeds",
        "`python benchmarks/study.py run mbpo_drq_std5k`",
        lambda root: ", ".join(f"{task} {interval_text(_success(root, 'mbpo_drq_std5k', task, 'drqv2'), 2, clip=(0.0, 1.0))}"
                               for task in TASKS)),
    Row("MBPO with the MetaWorld recipe's world model, button press, success at 30,000 frames, 3 seeds",
        "`python benchmarks/study.py run mbpo_recipe`",
        rl_success("mbpo_recipe", "button press", {"MBPO-baseline": "mbpo-baseline", "MBPO-CoCo": "mbpo-coco"})),
    Row("the MBPO runs' world models, branch ARC against the simulator (chance 1/3)",
        "`MUJOCO_GL=egl python recipes/eval_worldmodel.py checkpoint=CKPT data=D simulator_branches=true`",
        mbpo_world_models),
]


MAIN_JOB_SPLIT = (("ARC_forward_free", "ARC forward free"), ("ARC_forward_blocked", "ARC forward blocked"),
                  ("agent_kept_min", "agent kept (lowest action)"))
"""The branch table's columns the main-job table shows where its record holds them (records
written before the forward split and the agent count lack them: their table has none)."""


def render_main_job(root: Path = RESULTS) -> list[str]:
    """The main job's final table as its record holds it (one deterministic run, seed 0); no
    lines without the record."""
    try:
        record = load(root / MAIN_JOB)
    except MissingRecord:
        return []
    final, meta = record["metrics"]["final"], record["metrics"]["meta"]
    machine = record["machine"]
    extra = [(key, title) for key, title in MAIN_JOB_SPLIT if key in final]
    return ["| ARC_ref | ARC_inv | ARC of forward | " + "".join(f"{t} | " for _, t in extra)
            + "DE | PSNR | training / total time |",
            "|---|---|---|" + "---|" * len(extra) + "---|---|---|",
            f"| {final['ARC_ref']:.4f} | {final['ARC_inv']:.4f} | {final['ARC_per_action']['forward']:.4f} | "
            + "".join(f"{final[k]:.4f} | " for k, _ in extra)
            + f"{final['DE']:.4f} | {final['PSNR']:.2f} dB | {meta['train_seconds']:.0f} s / {meta['total_seconds']:.0f} s "
            f"({machine['cpu_count']} CPU cores, torch {machine['torch']}) |"]


def render(root: Path = RESULTS) -> list[str]:
    """The table's lines: the header, then a row per figure whose records are all present."""
    lines = list(HEADER)
    for row in ROWS + imagination_rows(root):
        try:
            figure = row.figure(root)
        except MissingRecord:
            continue
        lines.append(f"| {row.what} | {row.command} | {figure} |")
    return lines


def readme_table(text: str, source: str = "README", begin: str = BEGIN, end: str = END) -> list[str]:
    """The lines between the README's markers ``begin`` and ``end``."""
    if text.count(begin) != 1 or text.count(end) != 1:
        raise ValueError(f"{source} must hold {begin} and {end} once each")
    body = text.split(begin, 1)[1].split(end, 1)[0]
    return [line for line in body.strip("\n").splitlines()]


def check(readme: Path, root: Path = RESULTS) -> list[str]:
    """The differences between ``readme``'s tables and the rendered ones, one message per row."""
    text = readme.read_text()
    problems = []
    for begin, end, want in ((BEGIN, END, render(root)), (MAIN_BEGIN, MAIN_END, render_main_job(root))):
        if not want and begin not in text:
            continue  # no record and no table: nothing to compare
        have = readme_table(text, str(readme), begin, end)
        for i in range(max(len(have), len(want))):
            h = have[i] if i < len(have) else None
            w = want[i] if i < len(want) else None
            if h != w:
                name = (w or h).split("|")[1].strip()
                problems.append(f"{begin} row {i + 1} ({name!r}) differs:\n  README:   {h}\n  rendered: {w}")
    return problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=RESULTS, help="the records' folder")
    p.add_argument("--check", type=Path, default=None, metavar="README",
                   help="compare this file's table with the rendered one; exit 1 naming the rows that differ")
    args = p.parse_args(argv)
    if args.check is None:
        print("\n".join([MAIN_BEGIN, *render_main_job(args.results), MAIN_END, "",
                          BEGIN, *render(args.results), END]))
        return 0
    problems = check(args.check, args.results)
    for problem in problems:
        print(problem, file=sys.stderr)
    if not problems:
        print(f"{args.check}: the Results table is what the records render")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

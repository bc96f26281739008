"""The study runner: every study is a definition (``benchmarks/studies/<name>.toml``), run,
resumed, reused and recorded the same way, and reported by one paired report.

    python benchmarks/study.py list                                      # the studies and their questions
    python benchmarks/study.py run equal_compute --ratio 1.4 --seeds 0 1 2 3 4
    python benchmarks/study.py run metaworld_local50_ctx2k2_zero --seeds 0 1 2 --jobs 3
    python benchmarks/study.py report metaworld_local50_ctx2k2_zero      # tables and plot of what has run
    python benchmarks/study.py report metaworld_local50_ctx2k2_zero --evaluation eval_readout_mean.json
    python benchmarks/study.py run mbpo --set device=cuda --threads 4
    python benchmarks/study.py report mbpo_drq_std5k --mean-from 20000   # paired with mbpo's cells (its 'versus')

A **cell** is a recipe (``recipes/<recipe>.py``), its ``key=value`` options and a seed (and a
task, for studies over several): the study's ``options``, then ``--set``, then the run's own
options, then ``seed=``/``task=``. ``{data_dir}`` in an option is ``--data-dir``; a run's
``steps = "ratio"`` is ``round(--ratio * steps)`` (the equal-compute control); a run's
``from = "<label>"`` starts it from that run's checkpoint of the same seed (a warm start).
Each cell runs in its own process (``--threads`` torch threads, ``--jobs`` at a time) under
``<out>/<layout>``, where ``layout`` is the study's folder pattern.

A cell is **done** when a finished run of it exists under ``--out`` or is recorded under the
first ``--results`` folder, with the options asked for (compared as the recipe builds them,
option renames mapped by the recipe's alias table); one of other options stops the study,
naming them. Later ``--results`` folders lend their cells of equal options and are passed
over otherwise. An interrupted cell resumes from its saved state (after the same check); a
cell that another study under the same ``--out`` finished with equal options is linked in.
Each finished cell's **record** is written (whole, then renamed) to
``<results>/<layout>/record.json``: the command, the git commit, the machine, the options,
the seed and the recipe's ``metrics.json``. Records written before this runner (the recipe's
``metrics.json`` alone, at the same paths) are read as they are.

The report (``study_report.py``) writes ``<out>/<study>.md``, ``.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

# this checkout's library and the runner's sibling modules, also when imported from elsewhere
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

from provenance import git_commit, machine  # noqa: E402
from study_recipes import RECIPES, Recipe, option_pairs, read_metrics  # noqa: E402

from coco_rl.cli import flatten_dict  # noqa: E402
from coco_rl.io import label_slug, read_json, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFINITIONS = ROOT / "benchmarks" / "studies"
RECORD = "record.json"
FORMAT = "coco_rl.study/1"
_KEYS = {"recipe", "question", "runs", "options", "control", "pairs", "seeds", "tasks", "results", "layout",
         "shared_tokenizer", "versus", "report", "vars"}


@dataclass(frozen=True)
class Study:
    """A study's definition: its runs (label -> options), what they share, how they pair."""

    name: str
    recipe: str
    runs: dict[str, dict]
    options: dict = field(default_factory=dict)
    question: str = ""
    control: str | None = None
    pairs: tuple = ()
    seeds: tuple = (0, 1, 2)
    tasks: tuple = ()
    results: tuple = ()
    layout: str = "{study}/seed{seed}/{slug}"
    shared_tokenizer: bool = False
    versus: str | None = None
    report: dict = field(default_factory=dict)
    vars: dict = field(default_factory=dict)
    """Defaults of the ``{name}`` placeholders its options may hold (``--var name=value`` sets them)."""

    def comparisons(self) -> list[tuple[str, str]]:
        """``(run, reference)`` pairs of the paired table: ``pairs``, else every run against ``control``."""
        if self.pairs:
            return [tuple(p) for p in self.pairs]
        return [(label, self.control) for label in self.runs if self.control and label != self.control]


def load_study(name: str, folder: Path = DEFINITIONS) -> Study:
    """The study ``<folder>/<name>.toml``, checked: unknown keys, an unknown recipe, a control
    or pair naming no run, a ``from`` naming no run and two labels of one folder are errors."""
    path = Path(folder) / f"{name}.toml"
    if not path.is_file():
        raise SystemExit(f"no study {name!r} ({path}); the studies are {study_names(folder)}")
    with path.open("rb") as f:
        raw = tomllib.load(f)
    unknown = set(raw) - _KEYS
    if unknown:
        raise SystemExit(f"{path}: unknown keys {sorted(unknown)}; a study has {sorted(_KEYS)}")
    if raw.get("recipe") not in RECIPES:
        raise SystemExit(f"{path}: recipe={raw.get('recipe')!r}; the recipes are {sorted(RECIPES)}")
    if not raw.get("runs"):
        raise SystemExit(f"{path}: no [runs.<label>] tables: a study needs at least one run")
    # TOML reads a dotted key (loss.kind = "coco") as a nested table: options are dotted names
    raw["options"] = flatten_dict(raw.get("options", {}))
    raw["runs"] = {label: flatten_dict(opts) for label, opts in raw["runs"].items()}
    results = raw.get("results", ())
    results = [ROOT / r for r in ((results,) if isinstance(results, str) else results)]  # the checkout's record
    study = Study(name=name, **{**raw, "results": tuple(map(str, results)),
                                "seeds": tuple(raw.get("seeds", (0, 1, 2))), "tasks": tuple(raw.get("tasks", ())),
                                "pairs": tuple(tuple(p) for p in raw.get("pairs", ()))})
    named = [l for p in study.comparisons() for l in p] + [o["from"] for o in study.runs.values() if "from" in o]
    missing = sorted({label for label in named if label not in study.runs})
    if missing:
        raise SystemExit(f"{path}: {missing} named as a control, pair or 'from' but not among its runs {list(study.runs)}")
    slugs = [label_slug(label.replace("+", "plus")) for label in study.runs]
    if len(set(slugs)) < len(slugs):
        raise SystemExit(f"{path}: two run labels share a folder name ({slugs})")
    return study


def study_names(folder: Path = DEFINITIONS) -> list[str]:
    return sorted(p.stem for p in Path(folder).glob("*.toml"))


@dataclass(frozen=True)
class Cell:
    """One run of a study: its label, seed, task, full options and folder (under ``--out`` and ``--results``)."""

    study: str
    label: str
    seed: int
    task: str | None
    options: dict
    start_from: str | None
    folder: str


def folder_of(study: Study, label: str, seed: int, task: str | None) -> str:
    # "+ x" (warm-started) and "x" (from scratch) must not share a folder
    slug = label_slug(label.replace("+", "plus"))
    return study.layout.format(study=study.name, seed=seed, slug=slug, label=label, task=task or "")


def cells(study: Study, seeds=None, tasks=None, sets: dict | None = None, ratio: float | None = None,
          data_dir: str = "data", labels=None, variables: dict | None = None) -> list[Cell]:
    """The study's cells for ``seeds`` (default: the study's) and ``tasks``; ``labels`` keeps
    those runs (and their references, and what they start from); ``variables`` fill the options'
    ``{name}`` placeholders (over the study's ``vars``; ``{data_dir}`` and ``{seed}`` always)."""
    runs = dict(study.runs)
    if labels:
        unknown = set(labels) - set(runs)
        if unknown:
            raise SystemExit(f"unknown runs {sorted(unknown)} of study {study.name!r}; its runs are {list(runs)}")
        keep = set(labels) | {b for a, b in study.comparisons() if a in labels}  # and their references
        while starts := {runs[lb]["from"] for lb in keep if "from" in runs[lb]} - keep:  # what they start from
            keep |= starts
        runs = {lb: o for lb, o in runs.items() if lb in keep}
    out = []
    for task in (tasks or study.tasks or (None,)):
        for seed in (seeds if seeds is not None else study.seeds):
            for label, own in runs.items():
                fill = {**study.vars, **(variables or {}), "data_dir": data_dir, "seed": seed}
                opts = resolve_options(study, own, sets or {}, ratio, fill)
                start = opts.pop("from", None)
                opts.update({"task": task} if task else {})
                opts["seed"] = seed
                out.append(Cell(study.name, label, seed, task, opts, start, folder_of(study, label, seed, task)))
    return out


def resolve_options(study: Study, own: dict, sets: dict, ratio: float | None, fill: dict) -> dict:
    """A run's options: the study's, then ``sets``, then its own (``steps = "ratio"`` and the
    ``{name}`` placeholders of ``fill`` resolved)."""
    opts = {**study.options, **sets, **own}
    if opts.get("steps") == "ratio":
        if ratio is None:
            raise SystemExit("the equal-compute control needs --ratio (measure it with benchmarks/loss_step_time.py)")
        base = {**study.options, **sets}.get("steps")
        if base is None:
            from coco_rl.training import TrainConfig

            base = TrainConfig.cpu().steps
        opts["steps"] = round(ratio * int(base))
    try:
        return {k: v.format(**fill) if isinstance(v, str) else v for k, v in opts.items()}
    except KeyError as err:
        raise SystemExit(f"study {study.name!r}: an option needs --var {err.args[0]}=...; given {sorted(fill)}") from err


# ------------------------------------------------------------------------------ records
def make_record(cell: Cell, command: list[str], metrics: dict) -> dict:
    return {"format": FORMAT, "study": cell.study, "label": cell.label, "seed": cell.seed, "task": cell.task,
            "from": cell.start_from, "options": cell.options, "command": command, "commit": git_commit(),
            "machine": machine(), "metrics": metrics}


def read_record(folder: Path, recipe: Recipe) -> dict | None:
    """The record in ``folder``: its ``record.json``, else the recipe's ``metrics.json`` (a run
    finished under ``--out``, or recorded before this runner), read as a record without its
    command, commit and machine; ``None`` when there is neither."""
    path = folder / RECORD
    if path.is_file():
        record = read_json(path, error=SystemExit, what="a study record")
        if record.get("format") != FORMAT or "metrics" not in record:
            raise SystemExit(f"{path}: not a study record (format {record.get('format')!r}, want {FORMAT!r})")
        return {**record, "path": str(path)}
    path = folder / recipe.metrics_file
    if path.is_file():
        return {"format": "legacy", "metrics": read_metrics(path), "path": str(path)}
    return None


def mismatch(recipe: Recipe, record: dict, cell: Cell, want: Any) -> str:
    """``""`` when ``record`` is a finished run of ``cell``, else what differs."""
    try:
        diff = recipe.differences(recipe.config_of(record["metrics"]), want)
    except (KeyError, ValueError) as err:
        raise SystemExit(f"{record['path']}: not a finished run of {recipe.script} ({err!r})") from err
    if record["format"] == FORMAT and record.get("from") != cell.start_from:
        diff = ", ".join(filter(None, [diff, f"from={record.get('from')!r} (now {cell.start_from!r})"]))
    return diff


# ------------------------------------------------------------------------------ running
@dataclass
class Runner:
    """Runs and finds a study's cells: where outputs go (``out``), where records are kept
    (``results``: the first is written, later ones lend), and how runs are started."""

    study: Study
    out: Path
    results: tuple = ()
    data_dir: str = "data"
    threads: int = 1
    jobs: int = 1
    keep_going: bool = False
    """Go on after a cell that fails (it is named at the end, and a rerun resumes it)."""

    @property
    def recipe(self) -> Recipe:
        return RECIPES[self.study.recipe]

    def want(self, cell: Cell):
        """What the recipe builds from the cell's options (``SystemExit`` naming a bad one)."""
        try:
            return self.recipe.want(option_pairs(cell.options))
        except (ValueError, FileNotFoundError) as err:
            raise SystemExit(f"run {cell.label!r} seed {cell.seed}: {err}") from err

    def out_folder(self, cell: Cell) -> Path:
        """The cell's outputs: ``<out>/<layout>``, under the study's name where the layout has none
        (studies of one ``--out`` never share a folder)."""
        return self.out / cell.folder if "{study}" in self.study.layout else self.out / self.study.name / cell.folder

    def done(self, cell: Cell) -> dict | None:
        """The cell's finished record: under ``out``, else the first ``results`` folder (either
        of other options stops, naming them), else a later folder's of equal options."""
        want = self.want(cell)
        where = [(self.out_folder(cell), "--out"), *((Path(r) / cell.folder, "--results") for r in self.results[:1])]
        for folder, flag in where:
            record = read_record(folder, self.recipe)
            if record is None:
                continue
            diff = mismatch(self.recipe, record, cell, want)
            if diff:
                raise SystemExit(f"{record['path']}: run {cell.label!r} seed {cell.seed} was run with other options: "
                                 f"{diff}; delete it or pick another {flag}")
            if self.recipe.complete(record["metrics"], want):
                return record
        for root in self.results[1:]:
            record = read_record(Path(root) / cell.folder, self.recipe)
            if record and not mismatch(self.recipe, record, cell, want) and self.recipe.complete(record["metrics"], want):
                return record
        return None

    def keep(self, cell: Cell, record: dict) -> dict:
        """Write ``record`` to the first ``results`` folder unless it is there already (a
        recipe's ``metrics.json`` found under ``--out`` is recorded with no command)."""
        if record["format"] == "legacy" and Path(record["path"]).is_relative_to(self.out):
            record = {**make_record(cell, None, record["metrics"]), "path": record["path"]}
        if self.results:
            target = Path(self.results[0]) / cell.folder
            if not (target / RECORD).is_file() and not (target / self.recipe.metrics_file).is_file():
                write_json(target / RECORD, {k: v for k, v in record.items() if k != "path"}, indent=1)
        return record

    def twin(self, cell: Cell) -> Path | None:
        """A finished folder of another study under ``out`` with ``cell``'s options (studies
        of one ``--out`` share its tokenizer, so it is the run asked for), not a link itself."""
        if "{study}" not in self.study.layout:
            return None
        pattern = self.study.layout.format(study="*", seed=cell.seed, slug="*", label="*", task=cell.task or "")
        want = self.want(cell)
        own = Path(folder_of(self.study, cell.label, cell.seed, cell.task)).parts[0]
        for path in sorted(self.out.glob(pattern)):
            if path.is_symlink() or path.relative_to(self.out).parts[0] == own:
                continue
            record = read_record(path, self.recipe)
            if record and not mismatch(self.recipe, record, cell, want):
                return path
        return None

    def run(self, cell: Cell, shared: dict | None = None) -> dict:
        """The cell's record: found (:meth:`done`), linked from a twin, or run now (resumed
        when it has a saved state of its options) and recorded."""
        done = self.done(cell)
        if done is not None:
            return self.keep(cell, done)
        out, recipe = self.out_folder(cell), self.recipe
        state = recipe.state(out)
        resuming = state.is_file()
        if resuming:
            saved = recipe.state_config(read_json(state, error=SystemExit, what="a saved train state"))
            diff = saved is not None and recipe.differences(saved, self.want(cell))
            if diff:
                raise SystemExit(f"{state}: the unfinished run {cell.label!r} seed {cell.seed} was started with other "
                                 f"options: {diff}; delete {out} or pick another --out")
        elif not out.exists() and (twin := self.twin(cell)) is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.symlink_to(os.path.relpath(twin, out.parent), target_is_directory=True)
            return self.keep(cell, read_record(out, recipe))
        locations = {"out": str(out), "data_dir": self.data_dir, **(shared or {})}
        if cell.start_from:
            parent = self.out_folder(replace(cell, folder=folder_of(self.study, cell.start_from, cell.seed, cell.task)))
            parent = parent / "checkpoint"
            if not parent.is_dir():
                raise SystemExit(f"run {cell.label!r} seed {cell.seed} starts from {cell.start_from!r}, whose "
                                 f"checkpoint {parent} is not under this --out: run it here first")
            locations = {**locations, "init": str(parent), "tokenizer": ""}
        command = [sys.executable, str(ROOT / recipe.script), *option_pairs(cell.options),
                   *recipe.location_pairs(locations), *recipe.resume_pairs(resuming)]
        env = {**os.environ, "OMP_NUM_THREADS": str(self.threads), "MKL_NUM_THREADS": str(self.threads)}
        env.setdefault("MUJOCO_GL", "egl")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH", "")]))
        out.mkdir(parents=True, exist_ok=True)
        res = launch(command, env, out / "runner.log")
        if res.returncode:
            tail = (out / "runner.log").read_text()[-3000:] if (out / "runner.log").is_file() else ""
            raise RuntimeError(f"{' '.join(command)} failed (exit {res.returncode}); the end of {out / 'runner.log'}:\n{tail}")
        metrics = read_metrics(out / recipe.metrics_file)
        record = make_record(cell, ["python", recipe.script, *command[2:]], metrics)
        write_json(out / RECORD, record, indent=1)
        return self.keep(cell, {**record, "path": str(out / RECORD)})

    def run_all(self, todo: list[Cell]) -> list[dict]:
        """Every cell of ``todo``, ``jobs`` at a time; a warm-started cell after the one it starts from."""
        left = [c for c in todo if self.done(c) is None]
        shared = self.recipe.prepare(self, left)
        key = {(c.label, c.seed, c.task): i for i, c in enumerate(todo)}
        records: dict[int, dict | None] = {}
        failed: list[str] = []
        with tqdm(total=len(todo), desc=self.study.name, unit="cell") as bar:
            while len(records) < len(todo):
                # a cell whose start is not in this selection needs its checkpoint under --out (run() checks)
                ready = [i for i, c in enumerate(todo) if i not in records
                         and key.get((c.start_from, c.seed, c.task), -1) in (-1, *records)]
                with ThreadPoolExecutor(self.jobs) as pool:
                    for i, record in zip(ready, pool.map(lambda i: self._attempt(todo[i], shared, failed), ready)):
                        records[i] = record
                        bar.update()
        if failed:
            raise SystemExit(f"{len(failed)} cell(s) failed (a rerun resumes them):\n" + "\n".join(failed))
        return [records[i] for i in range(len(todo))]

    def _attempt(self, cell: Cell, shared: dict, failed: list[str]) -> dict | None:
        """:meth:`run`; with ``keep_going`` a failure is noted in ``failed`` instead of stopping the study."""
        try:
            return self.run(cell, shared)
        except RuntimeError as err:
            if not self.keep_going:
                raise
            failed.append(f"{cell.label!r} seed {cell.seed}{f' {cell.task}' if cell.task else ''}: {err}")
            return None


def launch(command: list[str], env: dict, log: Path) -> subprocess.CompletedProcess:
    """Run a recipe in its own process, its output written to ``log`` as it comes (the runner
    shows one progress bar; ``tail -f`` the log to follow a cell)."""
    with open(log, "w") as f:
        return subprocess.run(command, env=env, stdout=f, stderr=subprocess.STDOUT)


def _pairs(items: list[str], flag: str) -> dict[str, str]:
    bad = [item for item in items if "=" not in item]
    if bad:
        raise SystemExit(f"{flag} takes key=value, got {bad}")
    return dict(item.split("=", 1) for item in items)


def main(argv=None) -> dict | None:
    from study_report import report

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["run", "report", "list"])
    parser.add_argument("study", nargs="?")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="default: the study's")
    parser.add_argument("--tasks", nargs="+", default=None, help="default: the study's (studies over tasks)")
    parser.add_argument("--runs", nargs="+", default=None, metavar="LABEL", help="only these runs (and their control)")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="options of every run (the run's own win)")
    parser.add_argument("--ratio", type=float, default=None, help="CoCo / baseline step-time ratio (steps = 'ratio')")
    parser.add_argument("--results", nargs="+", default=None, metavar="DIR",
                        help="record folders (default: the study's): the first is written, later ones lend equal cells")
    parser.add_argument("--out", default=None, help="outputs and the report (default: outputs/study)")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--var", nargs="+", default=[], metavar="NAME=VALUE",
                        help="the study's {NAME} placeholders (e.g. models=outputs/study/equal_compute)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--keep-going", action="store_true", help="go on after a failed cell (named at the end)")
    parser.add_argument("--evaluation", default=None, metavar="FILE",
                        help="report: each run's FILE beside its record (e.g. eval_readout_mean.json) instead of its own final evaluation")
    parser.add_argument("--at", type=int, nargs="+", default=None, help="report (success studies): frame counts of the columns")
    parser.add_argument("--mean-from", type=int, default=None, help="report: also each run's mean success from these frames on")
    parser.add_argument("--versus", default=None, help="report: pair each run with its cells in this other study")
    args = parser.parse_args(argv)
    if args.command == "list":
        for name in study_names():
            print(f"{name:<40} {load_study(name).question}")
        return None
    if not args.study:
        raise SystemExit(f"name a study: {study_names()}")
    study = load_study(args.study)
    if args.evaluation and args.command != "report":
        raise SystemExit("--evaluation reads finished runs: use the report command")
    sets, variables = _pairs(args.set, "--set"), _pairs(args.var, "--var")
    runner = Runner(study, Path(args.out or "outputs/study"), tuple(args.results or study.results), args.data_dir,
                    args.threads, args.jobs, args.keep_going)
    todo = cells(study, args.seeds, args.tasks, sets, args.ratio, args.data_dir, args.runs, variables)
    if args.command == "run":
        runner.run_all(todo)
    return report(runner, todo, args, versus_of(runner, todo, args.versus or study.versus))


def versus_of(runner: Runner, todo: list[Cell], name: str | None) -> tuple[Runner, list[Cell]] | None:
    """The study ``name``'s runner and its cells of ``todo``'s labels, seeds and tasks, as
    that study defines them (its options, its record folders); ``None`` without a name."""
    if not name:
        return None
    other = load_study(name)
    labels = [lb for lb in dict.fromkeys(c.label for c in todo) if lb in other.runs]
    if not labels:
        raise SystemExit(f"--versus {name}: none of its runs {list(other.runs)} is a run of {runner.study.name!r}")
    tasks = sorted({c.task for c in todo if c.task}) or None
    theirs = Runner(other, runner.out, other.results, runner.data_dir)
    return theirs, [c for c in cells(other, sorted({c.seed for c in todo}), tasks, data_dir=runner.data_dir,
                                     labels=labels) if c.label in labels]


if __name__ == "__main__":
    main()

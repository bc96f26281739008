"""Paired studies over seeds (issue 11): CoCo against the baseline at equal compute, and
the variants of the cycle term, each reported as the mean paired difference with its 95%
t-interval.

    python benchmarks/loss_step_time.py --threads 1                    # the step-time ratio R
    python benchmarks/paired_study.py --study equal_compute --ratio R --seeds 0 1 2 3 4
    python benchmarks/paired_study.py --study cycle --seeds 0 1 2 3 4
    python benchmarks/paired_study.py --study cycle --report           # the tables only
    python benchmarks/paired_study.py --study equal_compute_eps05 --ratio R --seeds 0 1 2 --out outputs/paired_eps05
    python benchmarks/paired_study.py --study decoding --steps 1000 --seeds 0 1 2
    python benchmarks/paired_study.py --study metaworld --steps 6000 --seeds 0 1 2 --out outputs/paired_metaworld
    python benchmarks/paired_study.py --study metaworld_grid16 --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_grid16
    python benchmarks/paired_study.py --study metaworld_explore --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_explore
    python benchmarks/paired_study.py --study metaworld_explore_copy --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_explore
    python benchmarks/paired_study.py --study metaworld_local --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local_ctx2 --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50 --steps 12000 --seeds 0 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local_pix --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_detached --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_lag --steps 4000 --seeds 0 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_ctx2k2 --steps 4000 --seeds 0 1 2 --jobs 3 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_ctx2k2_nozero --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_ctx2k2_nomirror --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_ctx2k2_zero --steps 4000 --seeds 0 1 2 --out outputs/paired_metaworld_local
    python benchmarks/paired_study.py --study metaworld_local50_ctx2k2_zero_dec --steps 7000 --seeds 0 1 2 --out outputs/paired_metaworld_dec

Every run is ``recipes/train_worldmodel.py`` with the main job's defaults (the ``cpu``
preset) plus the run's options, in its own process with ``--threads`` torch threads,
``--jobs`` at a time. All runs of a study share the data and one tokenizer (trained first,
alone, from the first run's options and seed, into ``<out>/tokenizer``); a seed fixes the world model's initialisation and the batch order, so the
runs of one seed differ only in their options. **Equal compute**: the control of
``equal_compute`` (the plain loss) gets ``round(R * steps)`` steps, ``R`` being the ratio of
CoCo's training-step time to the baseline's measured on the same machine and thread count
(``benchmarks/loss_step_time.py``), so both get the same minutes rather than the same
steps; the runs' measured training seconds are reported beside the table.

Resumable: a run whose ``metrics.json`` exists and whose recorded options equal the ones
asked for is reused; other options stop with an error naming them. A run saves its train
state every ``SAVE_EVERY`` steps, so an interrupted one continues from its last save
(``resume=true``: bit for bit the run that was never stopped) after the same check. A run that this study
has not trained but another study under the same ``--out`` (so with the same tokenizer)
has, with equal recorded options, is linked in from there instead of trained again. Writes
``<out>/<study>.json`` (rows with their full options), ``<out>/<study>.md`` and
``<out>/<study>.png`` (the paired differences with their intervals). ``--report --evaluation
eval_readout_mean.json`` makes the same tables from another evaluation of each finished run,
the file of that name beside its ``metrics.json`` (``<out>/<study>_eval_readout_mean.*``).

``--results DIR`` keeps a record of the finished runs outside ``--out``: each run's
``metrics.json`` is copied to ``DIR/<study>/seed<k>/<run>/`` when it finishes, and a run
recorded there with equal options is done (not trained again; the tables read it), so that a
study can be spread over machines whose outputs are lost. A recorded run of other options
stops the study, naming them. The repository's record is ``benchmarks/results/paired``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from coco_rl.evaluation.stats import format_difference, paired_difference
from coco_rl.io import differing_options, label_slug, read_json, write_json
from coco_rl.models import TokenizerConfig
from coco_rl.cli import flatten, set_options
from coco_rl.training import TrainConfig
from coco_rl.training.config import DERIVED, recorded_options
from coco_rl.training.trainer import train_tokenizer_only

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("ARC_ref", "ARC_inv", "ARC_left", "ARC_right", "ARC_forward", "DE", "PSNR")

# the MetaWorld runs: "{data_dir}" is --data-dir; a longer tokenizer (the arm moves a few pixels a step)
_METAWORLD = {"data.name": "{data_dir}/metaworld", "eval.horizon": 4, "tokenizer.steps": 2000}
# the collection with half its steps random (python -m coco_rl.data.metaworld --root <data-dir>/metaworld_explore ...)
_EXPLORE = {**_METAWORLD, "data.name": "{data_dir}/metaworld_explore"}
_LOCAL = {**_EXPLORE, "model.tokenizer.encoder_norm": "channel", "model.tokenizer.encoder_kernel": 1, "model.transformer.copy_logit": 6.0}
# five times the data (metaworld_explore50), then with the heads detached, then also with two
# context frames and two-step windows
_LOCAL50 = {**_LOCAL, "data.name": "{data_dir}/metaworld_explore50"}
_DETACHED50 = {**_LOCAL50, "model.transformer.detach_heads": True}
_LAG = {**_DETACHED50, "model.context_frames": 2, "horizon": 2}
# the two runs of metaworld_local50_ctx2k2, which its term-by-term studies hold beside a variant
_CTX2K2 = {"baseline": {"loss.kind": "baseline", **_LAG}, "coco": {**_LAG}}
# study -> (control label, {label: options}); "steps": "ratio" marks the equal-compute control
STUDIES = {
    "equal_compute": ("baseline", {
        "baseline": {"loss.kind": "baseline", "steps": "ratio"},
        "coco": {},
    }),
    "cycle": ("coco, no cycle", {
        "coco, no cycle": {"loss.lambda_cyc": 0.0},
        "coco, paper's cycle": {"loss.lambda_cyc": 1.0},
        "coco, cycle from the true frame": {"loss.lambda_cyc": 1.0, "loss.cycle_context": "true"},
    }),
    # issue 10: the quality of frame decoding against token decoding at the same steps (plain loss)
    "model.transformer.decoding": ("token decoding", {
        "token decoding": {"loss.kind": "baseline", "model.transformer.decoding": "token"},
        "frame decoding": {"loss.kind": "baseline"},
        "frame decoding, no grid convolution": {"loss.kind": "baseline", "model.transformer.grid_conv": False},
    }),
    # issue 12: equal compute on a Mini-SSMB whose policy acts at random half the time
    # (python -m coco_rl.data.mini_ssmb --root <data-dir>/mini_ssmb_eps05 --epsilon 0.5 --n-train 6000 --n-test 1000): ~4.7x
    # the blocked forward moves of the default data, which its models cannot plan around
    "equal_compute_eps05": ("baseline", {
        "baseline": {"loss.kind": "baseline", "steps": "ratio", "data.name": "{data_dir}/mini_ssmb_eps05"},
        "coco": {"data.name": "{data_dir}/mini_ssmb_eps05"},
    }),
    # issue 11, target 4: continuous control on the library's MetaWorld collection
    # (python -m coco_rl.data.metaworld --root <data-dir>/metaworld), delta-form evaluation
    "metaworld": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_METAWORLD},
        "coco": {**_METAWORLD},
        # the inverse actions supervised with real transitions: does the cycle make actions matter here?
        "coco, cycle from the true frame": {"loss.lambda_cyc": 1.0, "loss.cycle_context": "true", **_METAWORLD},
    }),
    # the same on a 16 x 16 token grid (4x4-pixel patches): a tokenizer that draws the arm
    "metaworld_grid16": ("baseline", {
        "baseline": {"loss.kind": "baseline", "model.tokenizer.grid": 16, **_METAWORLD},
        "coco": {"model.tokenizer.grid": 16, **_METAWORLD},
    }),
    # behaviour data that decouples the action from the state: half the steps uniform random,
    # action repeat 4 so that a step moves the arm past the tokenizer's error
    # (python -m coco_rl.data.metaworld --root <data-dir>/metaworld_explore --action-repeat 4 --explore 0.5)
    "metaworld_explore": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_EXPLORE},
        "coco": {**_EXPLORE},
    }),
    # the same with the copy logit: the slots start out copying their tokens, so the steps go to
    # what the action moves (same --out as metaworld_explore: the same tokenizer)
    "metaworld_explore_copy": ("baseline", {
        "baseline": {"loss.kind": "baseline", "model.transformer.copy_logit": 6.0, **_EXPLORE},
        "coco": {"model.transformer.copy_logit": 6.0, **_EXPLORE},
    }),
    # the same data on a per-patch tokenizer encoder (per-position norm, 1x1 residual
    # convolutions): a token changes only where its own patch does (GroupNorm's frame-wide
    # statistics and 3x3 reach flip a third of the tokens of unchanged patches), plus the copy
    # logit; its own tokenizer, so its own --out
    "metaworld_local": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_LOCAL},
        "coco": {**_LOCAL},
    }),
    # the same with two context frames: MetaWorld's hand follows its mocap target with a lag of
    # about one agent step (at action repeat 4 a pulse moves it 9, 18, 7 mm in the three steps
    # after), so one frame hides the motion already under way; two frames show it
    "metaworld_local_ctx2": ("baseline", {
        "baseline": {"loss.kind": "baseline", "model.context_frames": 2, **_LOCAL},
        "coco": {"model.context_frames": 2, **_LOCAL},
    }),
    # the same on five times the data (python -m coco_rl.data.metaworld --root
    # <data-dir>/metaworld_explore50 --action-repeat 4 --explore 0.5 --episodes 50: the same
    # test episodes, 30,000 training transitions instead of 6,000)
    "metaworld_local50": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_LOCAL50},
        "coco": {**_LOCAL50},
    }),
    # the reward head's MSE on MetaWorld's raw rewards (up to 40 a step at action repeat 4) has a
    # gradient ~60x the cross-entropy's at the start, and the step clips the total norm to 1:
    # without it, and with the decoded-pixel loss and its rounded-mean readout (same --out: the
    # same tokenizer)
    "metaworld_local_pix": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_LOCAL},
        "baseline, no reward loss": {"loss.kind": "baseline", "loss.lambda_reward": 0.0, **_LOCAL},
        "baseline, no reward loss, decoded pixels": {"loss.kind": "baseline", "loss.lambda_reward": 0.0, "loss.lambda_pix": 100.0,
                                                     "model.transformer.readout": "mean", **_LOCAL},
        "baseline, detached heads": {"loss.kind": "baseline", "model.transformer.detach_heads": True, **_LOCAL},
    }),
    # baseline against CoCo with the heads detached, on five times the data (the models of
    # metaworld_local_pix overfit 6,000 transitions); same --out: the same tokenizer
    "metaworld_local50_detached": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_DETACHED50},
        "coco": {**_DETACHED50},
    }),
    # the hand lags its target by about a step: two context frames show the motion under way,
    # and two-step windows (horizon=2) teach what a_t does at t+2, where most of its effect is
    "metaworld_local50_lag": ("baseline", {
        "baseline": {"loss.kind": "baseline", **_DETACHED50},
        "baseline, 2 context frames, K=2": {"loss.kind": "baseline", **_LAG},
    }),
    # baseline against CoCo in metaworld_local50_lag's winning form (two context frames,
    # two-step windows, the heads detached)
    "metaworld_local50_ctx2k2": ("baseline", _CTX2K2),
    # the same CoCo without its zero term: the lagging hand goes on moving after a zero action
    # (the simulator's own DE is 0.71), so "the zero action leaves s_t" is not true here
    "metaworld_local50_ctx2k2_nozero": ("baseline", {**_CTX2K2, "coco, no zero term": {**_LAG, "loss.lambda_zero": 0.0}}),
    # and without its mirror term: the mirrored corner view (dx and dy swapped) is not a scene
    # the simulator renders, and CoCo without the zero term (the mirror term alone) scored below
    # the baseline
    "metaworld_local50_ctx2k2_nomirror": ("baseline", {**_CTX2K2, "coco, no mirror term": {**_LAG, "loss.lambda_mir": 0.0}}),
    # the baseline against the CoCo that the term-by-term study left for MetaWorld (zero term
    # only, the MBPO recipe's default): its runs are linked from the nomirror study when present
    "metaworld_local50_ctx2k2_zero": ("baseline", {"baseline": _CTX2K2["baseline"],
                                                   "coco, no mirror term": {**_LAG, "loss.lambda_mir": 0.0}}),
    # the same with the tokenizer's decoder refined on its frozen codes after the tokenizer phase
    # (coco_rl.training.decoder): the same codes, sharper frames, so a higher delta-form ceiling
    "metaworld_local50_ctx2k2_zero_dec": ("baseline", {
        "baseline": {**_CTX2K2["baseline"], "tokenizer.decoder_steps": 2000},
        "coco, no mirror term": {**_LAG, "loss.lambda_mir": 0.0, "tokenizer.decoder_steps": 2000}}),
}
LOCATION_KEYS = ("out", "data.dir", "tokenizer.init", "progress", "resume", "save_every")
SAVE_EVERY = 250
"""Training steps between a run's saved train states: an interrupted study loses at most these."""


def run_options(args, options: dict) -> dict:
    """The full ``TrainConfig`` options of one run, dotted (``steps="ratio"`` resolved)."""
    opts = dict(options)
    if opts.get("steps") == "ratio":
        if args.ratio is None:
            raise SystemExit("the equal-compute control needs --ratio (measure it with benchmarks/loss_step_time.py)")
        opts["steps"] = round(args.ratio * (args.steps or TrainConfig.cpu().steps))
    elif args.steps:
        opts.setdefault("steps", args.steps)
    if isinstance(opts.get("data.name"), str):
        opts["data.name"] = opts["data.name"].format(data_dir=args.data_dir)
    opts.update({"eval.every": 0, "eval.final_states": args.final_eval_states, "progress": False, "resume": True,
                 "save_every": SAVE_EVERY})
    return flatten(set_options(TrainConfig.cpu(), opts))


def differing(a: dict, b: dict) -> dict:
    """The options on which two runs' configs (dotted, or as recorded) disagree."""
    return differing_options(_located(recorded_options(a)), _located(recorded_options(b)), ignore=LOCATION_KEYS,
                             defaults=flatten(TrainConfig()))


def _located(options: dict) -> dict:
    """``options`` with a dataset path read as its folder name: a study's ``data`` is
    ``{data_dir}/<name>``, and ``--data-dir`` is a location (one run may be recorded from
    ``data``, another from ``/abs/data``), not an option."""
    data = options.get("data.name")
    return {**options, "data.name": Path(data).name} if isinstance(data, str) and "/" in data else options


def same_run_elsewhere(args, seed: int, want: dict) -> Path | None:
    """A finished run folder of another study under ``--out`` (``<out>/<study>/seed<k>/<run>``,
    not a link itself) whose recorded options equal ``want``, or ``None``. The studies of one
    ``--out`` share its tokenizer, so such a run is the run this study asks for."""
    for metrics in sorted(Path(args.out).glob(f"*/seed{seed}/*/metrics.json")):
        folder = metrics.parent
        if folder.parent.parent.name == args.study or folder.is_symlink():
            continue
        try:
            config = json.loads(metrics.read_text())["meta"]["config"]
        except (json.JSONDecodeError, KeyError) as err:
            raise SystemExit(f"{metrics}: not a finished run's metrics ({err!r}); delete it") from err
        if not differing(config, want):
            return folder
    return None


def _read_checked(path: Path, want: dict, what: str, refusal: str) -> dict:
    """``path``'s JSON (a run's ``metrics.json`` or saved train state), its ``meta.config``
    checked to equal ``want``: other options stop with ``"<path>: <what> <those options>; <refusal>"``."""
    saved = read_json(path, error=SystemExit, what=what)
    diff = differing(saved["meta"]["config"], want)
    if diff:
        detail = ", ".join(f"{k}={old!r} (now {new!r})" for k, (old, new) in diff.items())
        raise SystemExit(f"{path}: {what} with other options: {detail}; {refusal}")
    return saved


def _finished(metrics: Path, label: str, seed: int, want: dict, where: str) -> dict:
    """A finished run's ``metrics.json``, checked to have been trained with ``want``."""
    return _read_checked(metrics, want, f"run {label!r} seed {seed} was trained", f"delete it or pick another {where}")


def unfinished_step(out: Path, label: str, seed: int, want: dict) -> int | None:
    """The step of an interrupted run's saved train state under ``out`` (it resumes from
    there), checked to be of ``want``'s options; ``None`` without one."""
    state = out / "train_state" / "state.json"
    if not state.exists():
        return None
    saved = _read_checked(state, want, f"the unfinished run {label!r} seed {seed} was started",
                          f"delete {out} or pick another --out")
    return int(saved["step"])


def run_folder(root: str | Path, study: str, label: str, seed: int) -> Path:
    """``<root>/<study>/seed<k>/<run>``: a run's folder under ``--out``, or its record under ``--results``."""
    return Path(root) / study / f"seed{seed}" / label_slug(label)


def recorded_metrics(args, label: str, seed: int) -> Path | None:
    """Where ``--results`` records run ``label`` of ``seed`` (``None`` without ``--results``)."""
    return run_folder(args.results, args.study, label, seed) / "metrics.json" if args.results else None


def finished_run(args, label: str, seed: int, want: dict) -> dict | None:
    """The run's ``metrics.json`` under ``--out``, else its record under ``--results``
    (each checked against ``want``), else ``None``."""
    metrics = run_folder(args.out, args.study, label, seed) / "metrics.json"
    if metrics.exists():
        return _finished(metrics, label, seed, want, "--out")
    record = recorded_metrics(args, label, seed)
    if record is not None and record.exists():
        return _finished(record, label, seed, want, "--results")
    return None


def train(args, label: str, seed: int, options: dict, tokenizer: Path | None) -> dict:
    out = run_folder(args.out, args.study, label, seed)
    metrics = out / "metrics.json"
    want = {**options, "seed": seed}
    record = recorded_metrics(args, label, seed)
    done = finished_run(args, label, seed, want)
    if done is not None:
        if not metrics.exists():
            print(f"recorded {label!r} seed {seed}: {record}", flush=True)
        elif record is not None and not record.exists():
            write_json(record, done, indent=1)
        return done
    unfinished = unfinished_step(out, label, seed, want)
    twin = None if out.exists() else same_run_elsewhere(args, seed, want)  # an unfinished run resumes
    if twin is not None:
        # another study of this --out (the same tokenizer) trained these very options: link
        # its folder in rather than train the run again
        out.parent.mkdir(parents=True, exist_ok=True)
        out.symlink_to(os.path.relpath(twin, out.parent), target_is_directory=True)
        print(f"reuse {label!r} seed {seed}: {twin}", flush=True)
        return json.loads(metrics.read_text())
    pairs = [f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in want.items()
             if k not in ("out", "tokenizer.init", "init", "data.dir", *DERIVED) and v != ""]
    pairs += [f"out={out}", f"data.dir={args.data_dir}"]
    if tokenizer is not None:
        pairs.append(f"tokenizer.init={tokenizer}")
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, str(ROOT / "recipes" / "train_worldmodel.py"), *pairs]
    print(f"start {label!r} seed {seed}" + (f" from its saved step {unfinished}" if unfinished else ""), flush=True)
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-3000:]}")
    print(f"done  {label!r} seed {seed}", flush=True)
    done = json.loads(metrics.read_text())
    if record is not None:
        write_json(record, done, indent=1)  # complete, then renamed
    return done


def train_shared_tokenizer(args, seed: int, options: dict, tokenizer: Path) -> None:
    """The study's tokenizer, alone and first (with every thread the jobs will use), from the
    first run's options and seed; then all runs start from it at once."""
    job = Path(args.out) / ".tokenizer_job"
    shutil.rmtree(job, ignore_errors=True)
    cfg = set_options(TrainConfig(), {**options, "seed": seed, "out": str(job), "data.dir": args.data_dir, "progress": True})
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, args.threads * args.jobs))
    print(f"tokenizer: {cfg.tokenizer.steps} steps on {cfg.data.name}", flush=True)
    try:
        trained = train_tokenizer_only(cfg)
    finally:
        torch.set_num_threads(threads)
    trained.replace(tokenizer)  # the same file system: complete, then visible under its name
    shutil.rmtree(job, ignore_errors=True)


def check_shared_tokenizer(tokenizer: Path, options: dict) -> None:
    """Stop, naming both, when ``<out>/tokenizer`` is of another architecture than a run's
    (another study's tokenizer under the same ``--out``)."""
    # a tokenizer saved before a field existed was built as its default is
    have = {**dataclasses.asdict(TokenizerConfig()),
            **json.loads((tokenizer / "config.json").read_text())["model"]["tokenizer"]}
    have["levels"] = list(have["levels"])
    want = {k[len("model.tokenizer."):]: v for k, v in recorded_options(options).items() if k.startswith("model.tokenizer.")}
    want["levels"] = list(want["levels"])
    if have != want:
        raise SystemExit(f"{tokenizer} is a tokenizer {have}, the runs of this study need {want}: "
                         "give the study its own --out")


def row(label: str, seed: int, done: dict) -> dict:
    final = done["final"]
    per = final.get("ARC_per_action", {})
    values = {"ARC_ref": final["ARC_ref"], "ARC_inv": final["ARC_inv"], "DE": final["DE"], "PSNR": final["PSNR"],
              **{f"ARC_{a}": v for a, v in per.items()}}
    return {"label": label, "seed": seed, **values, "steps": done["meta"]["steps"],
            "train_seconds": done["meta"]["train_seconds"], "options": done["meta"]["config"]}


def evaluation_row(args, label: str, seed: int, done: dict, name: str) -> dict | None:
    """``row`` with the metrics of the evaluation file ``name`` beside the run's ``metrics.json``
    (under ``--out``, else under ``--results``), e.g. ``eval_readout_mean.json`` (the
    ``metrics.json`` of ``recipes/eval_worldmodel.py``); ``None`` where neither has it."""
    roots = [args.out] + ([args.results] if args.results else [])
    for root in roots:
        path = run_folder(root, args.study, label, seed) / name
        if path.exists():
            table = read_json(path, error=SystemExit, what=f"run {label!r} seed {seed}'s {name}")
            if "metrics" not in table:
                raise SystemExit(f"{path}: not an evaluation's metrics.json (no 'metrics' entry)")
            return row(label, seed, {**done, "final": table["metrics"]})
    return None


def report(study: str, rows: list[dict], title: str | None = None) -> str:
    """The study's tables under ``### <title>`` (default: the study's name)."""
    control, runs = STUDIES[study]
    # per-action ARC exists on Mini-SSMB only (the delta form has ARC_ref / ARC_inv)
    metrics = [k for k in METRICS if rows and all(k in r for r in rows)]
    by = {label: {r["seed"]: r for r in rows if r["label"] == label} for label in runs}
    lines = [f"### {title or study}", "", "| run | seeds | steps | train s | " + " | ".join(metrics) + " |",
             "|" + "---|" * (len(metrics) + 4)]
    for label, seeds in by.items():
        if not seeds:
            continue
        rs = list(seeds.values())
        mean = lambda k: sum(r.get(k, float("nan")) for r in rs) / len(rs)  # noqa: E731
        lines.append(f"| {label} | {','.join(map(str, sorted(seeds)))} | {rs[0]['steps']} | {mean('train_seconds'):.0f} | "
                     + " | ".join(f"{mean(k):.3f}" for k in metrics) + " |")
    lines += ["", f"Paired differences (run − {control!r}, same seed), mean [95% t-interval]:", "",
              "| run | seeds | " + " | ".join(f"Δ{k}" for k in metrics) + " |", "|" + "---|" * (len(metrics) + 2)]
    for label, seeds in by.items():
        common = sorted(set(seeds) & set(by[control]))
        if label == control or len(common) < 2:
            continue
        cells = [format_difference(paired_difference([seeds[s][k] for s in common], [by[control][s][k] for s in common]))
                 for k in metrics]
        lines.append(f"| {label} | {','.join(map(str, common))} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(study: str, rows: list[dict], path: Path):
    from coco_rl.viz import _pyplot, save_figure

    control, runs = STUDIES[study]
    by = {label: {r["seed"]: r for r in rows if r["label"] == label} for label in runs}
    labels = [lb for lb in runs if lb != control and len(set(by[lb]) & set(by[control])) >= 2]
    if not labels:
        return None
    keys = ("ARC_ref", "ARC_inv", "DE", "PSNR")
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 0.6 * len(labels) + 1.6), sharey=True)
    for ax, key in zip(axes, keys):
        for i, label in enumerate(labels):
            common = sorted(set(by[label]) & set(by[control]))
            r = paired_difference([by[label][s][key] for s in common], [by[control][s][key] for s in common])
            ax.errorbar(r["mean"], i, xerr=[[r["mean"] - r["low"]], [r["high"] - r["mean"]]], fmt="o",
                        color="#1f77b4" if r["significant"] else "grey", capsize=3)
            ax.plot([by[label][s][key] - by[control][s][key] for s in common], [i] * len(common), "k.", markersize=3)
        ax.axvline(0, color="grey", linewidth=0.8)
        ax.locator_params(axis="x", nbins=4)  # small ranges otherwise print overlapping 4-decimal ticks
        ax.tick_params(axis="x", labelsize=7)
        ax.set_title(f"Δ{key}", fontsize=9)
    axes[0].set_yticks(range(len(labels)))
    axes[0].set_yticklabels(labels, fontsize=8)
    fig.suptitle(f"{study}: run minus {control!r}, same seed (95% t-interval; grey: not significant)", fontsize=9)
    return save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", choices=list(STUDIES), required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=0, help="steps of every run but the equal-compute control (0: the main job's)")
    parser.add_argument("--ratio", type=float, default=None, help="CoCo / baseline step-time ratio (equal_compute)")
    parser.add_argument("--final-eval-states", type=int, default=0, help="test states of each run's evaluation (0: all)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default="outputs/paired_study")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--results", default=None, help="a record of finished runs' metrics.json (e.g. "
                        "benchmarks/results/paired): runs recorded there are done, runs finished here are copied there")
    parser.add_argument("--report", action="store_true", help="tables from the finished runs only")
    parser.add_argument("--runs", nargs="+", default=None, metavar="LABEL", help="only these runs of the study (the control always)")
    parser.add_argument("--evaluation", default=None, metavar="FILE",
                        help="with --report: the tables of each run's FILE beside its metrics.json (e.g. "
                             "eval_readout_mean.json) instead of the run's own final evaluation; written as <study>_<FILE stem>.*")
    args = parser.parse_args()
    if args.evaluation and not args.report:
        raise SystemExit("--evaluation reads finished runs: give --report too")
    control, runs = STUDIES[args.study]
    if args.runs:
        unknown = set(args.runs) - set(runs)
        if unknown:
            raise SystemExit(f"unknown runs {sorted(unknown)} of study {args.study!r}; its runs are {list(runs)}")
        runs = {label: opts for label, opts in runs.items() if label == control or label in args.runs}
    out = Path(args.out)
    tokenizer = out / "tokenizer"
    todo = [(label, seed, run_options(args, opts)) for seed in args.seeds for label, opts in runs.items()]
    rows = []
    if args.report:
        for label, seed, opts in todo:
            done = finished_run(args, label, seed, {**opts, "seed": seed})
            if done is None:
                continue
            r = evaluation_row(args, label, seed, done, args.evaluation) if args.evaluation else row(label, seed, done)
            if r is None:
                print(f"run {label!r} seed {seed}: finished, but no {args.evaluation} beside it", flush=True)
            else:
                rows.append(r)
    else:
        if not (tokenizer / "config.json").exists():
            train_shared_tokenizer(args, todo[0][1], todo[0][2], tokenizer)
        for _, _, opts in todo:
            check_shared_tokenizer(tokenizer, opts)
        with ThreadPoolExecutor(args.jobs) as pool:
            futures = [(label, seed, pool.submit(train, args, label, seed, opts, tokenizer)) for label, seed, opts in todo]
            rows += [row(label, seed, f.result()) for label, seed, f in futures]
    rows.sort(key=lambda r: (r["seed"], list(runs).index(r["label"])))
    text = report(args.study, rows, f"{args.study}, {args.evaluation}" if args.evaluation else None)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    stem = args.study + (f"_{Path(args.evaluation).stem}" if args.evaluation else "")
    (out / f"{stem}.json").write_text(json.dumps({"study": args.study, "control": control, "rows": rows,
                                                  "evaluation": args.evaluation}, indent=2))
    (out / f"{stem}.md").write_text(text)
    print(f"plot: {plot(args.study, rows, out / f'{stem}.png')}")


if __name__ == "__main__":
    main()

"""The study script's row bookkeeping (benchmarks/controllability_study.py), on tiny fake rows."""

import importlib.util
from pathlib import Path

import pytest

from coco_rl.training import TrainConfig

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "controllability_study.py"
_spec = importlib.util.spec_from_file_location("controllability_study", _PATH)
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)

COMMON = {"data.name": "small", "steps": 800, "eval.final_states": 600, "eval.every": 0, "tokenizer.steps": 1000}


def _row(seed, label, init=None, overrides=None, **common):
    cfg = study.run_config({**COMMON, **common}, [], overrides or {"loss.kind": "baseline"}, seed, Path(f"/o/seed{seed}/{label}"))
    return {"seed": seed, "ARC_ref": 0.5, "options": study.row_options(cfg, init)}


def test_run_config_is_a_train_config_with_the_run_overrides_last():
    cfg = study.run_config(COMMON, ["loss.lambda_zero=2", "loss.cf_fraction=0.5"], {"loss.kind": "coco", "loss.cf_fraction": 0.25}, 3,
                           Path("/o/x"))
    assert isinstance(cfg, TrainConfig)
    # by hand: the cpu preset, then COMMON, then the command line, then the run's own fields
    expected = TrainConfig.cpu()
    expected.data.name, expected.steps, expected.eval.final_states, expected.eval.every = "small", 800, 600, 0
    expected.tokenizer.steps, expected.loss.lambda_zero, expected.loss.cf_fraction, expected.loss.kind = 1000, 2.0, 0.25, "coco"
    expected.seed, expected.out = 3, "/o/x"
    assert cfg == expected
    with pytest.raises(ValueError, match="preset="):
        study.run_config(COMMON, ["preset=full"], {}, 0, Path("/o"))


def test_differing_options_names_each_key_and_skips_locations():
    a = {"steps": 800, "optim.lr": 1e-3, "out": "/a", "data.dir": "x", "seed": 0}
    b = {"steps": 400, "optim.lr": 1e-3, "out": "/b", "data.dir": "y", "seed": 1, "loss.cf_warmup": 400}
    assert study.differing_options(a, b) == {"loss.cf_warmup": (None, 400), "steps": (800, 400)}
    assert study.differing_options(a, b, ignore=("loss.cf_warmup",)) == {"steps": (800, 400)}


def test_a_resumed_study_reuses_only_a_row_with_the_same_options():
    runs = [_row(0, "+ coco", "pretrain: baseline", {"loss.kind": "coco"})]
    same = _row(0, "+ coco", "pretrain: baseline", {"loss.kind": "coco"})["options"]
    assert study.find_row(runs, 0, same, "study.json", "+ coco") is runs[0]
    assert study.find_row(runs, 1, same, "study.json", "+ coco") is None  # another seed: run it
    fewer_steps = _row(0, "+ coco", "pretrain: baseline", {"loss.kind": "coco"}, steps=400)["options"]
    with pytest.raises(ValueError, match=r"study.json: row .+ coco. seed 0 was run with other options: steps=800 \(now steps=400\)"):
        study.find_row(runs, 0, fewer_steps, "study.json", "+ coco")
    other_start = _row(0, "+ coco", "+ baseline", {"loss.kind": "coco"})["options"]
    with pytest.raises(ValueError, match=r"from='pretrain: baseline' \(now from='\+ baseline'\)"):
        study.find_row(runs, 0, other_start, "study.json", "+ coco")
    old = [{"seed": 0, "ARC_ref": 0.1}]  # a row written before rows stored their options
    with pytest.raises(ValueError, match="records no options"):
        study.find_row(old, 0, same, "study.json", "+ coco")


def test_merge_refuses_mixed_step_counts_and_accepts_matching_folders():
    a = {"warmstart": {"pretrain: baseline": [_row(0, "pretrain: baseline")],
                       "+ coco": [_row(0, "+ coco", "pretrain: baseline", {"loss.kind": "coco"})]}}
    b = {"warmstart": {"+ coco": [_row(1, "+ coco", "pretrain: baseline", {"loss.kind": "coco"})]}}
    merged = study.merge_results({"A": a, "B": b})
    assert [r["seed"] for r in merged["warmstart"]["+ coco"]] == [0, 1]
    assert [r["seed"] for r in merged["warmstart"]["pretrain: baseline"]] == [0]
    # the same label, another step count
    c = {"warmstart": {"+ coco": [_row(2, "+ coco", "pretrain: baseline", {"loss.kind": "coco"}, steps=400)]}}
    with pytest.raises(ValueError, match=r"\(C\).*steps=400 vs steps=800"):
        study.merge_results({"A": a, "C": c})
    # two labels of one folder: the options neither sets itself (final_eval_states) must agree too
    d = {"warmstart": {"pretrain: baseline": [_row(0, "pretrain: baseline")],
                       "+ coco, ramp": [_row(0, "+ coco, ramp", "pretrain: baseline", {"loss.kind": "coco", "loss.cf_warmup": 400},
                                             **{"eval.final_states": 100})]}}
    with pytest.raises(ValueError, match="eval.final_states=100 vs eval.final_states=600"):
        study.merge_results({"D": d})
    # ... while what each label sets itself (loss, cf_warmup, its start) may differ
    e = {"warmstart": {"pretrain: baseline": [_row(0, "pretrain: baseline")],
                       "+ coco, ramp": [_row(0, "+ coco, ramp", "pretrain: baseline", {"loss.kind": "coco", "loss.cf_warmup": 400})]}}
    assert set(study.merge_results({"E": e})["warmstart"]) == {"pretrain: baseline", "+ coco, ramp"}
    with pytest.raises(ValueError, match="in another folder too"):
        study.merge_results({"A": a, "A2": a})

"""benchmarks/paired_study.py: options, resume checks and the paired table (fake runs)."""

import argparse
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("paired_study", ROOT / "benchmarks" / "paired_study.py")
study = importlib.util.module_from_spec(spec)
spec.loader.exec_module(study)


def args(**kw):
    base = dict(study="equal_compute", steps=0, ratio=1.5, final_eval_states=0, threads=1, jobs=1,
                out="unused", data_dir="data", report=False, results=None)
    return argparse.Namespace(**{**base, **kw})


def test_equal_compute_control_gets_ratio_times_the_steps():
    a = args(steps=1000, ratio=1.37)
    assert study.run_options(a, {"loss.kind": "baseline", "steps": "ratio"})["steps"] == 1370
    assert study.run_options(a, {})["steps"] == 1000
    assert study.run_options(args(), {})["loss.kind"] == "coco"  # the main job's defaults underneath
    with pytest.raises(SystemExit, match="--ratio"):
        study.run_options(args(ratio=None), {"steps": "ratio"})


def fake_row(label, seed, arc, de):
    return {"label": label, "seed": seed, "ARC_ref": arc, "ARC_inv": arc, "ARC_left": arc, "ARC_right": arc,
            "ARC_forward": arc, "DE": de, "PSNR": 45.0, "steps": 10, "train_seconds": 1.0, "options": {}}


def test_report_gives_paired_intervals_by_hand():
    rows = [fake_row("baseline", s, 0.9, 1.0) for s in range(3)]
    # coco - baseline: ARC differences 0.02, 0.03, 0.04 (mean 0.03, sd 0.01, t_{.975,2} = 4.303)
    rows += [fake_row("coco", s, 0.9 + 0.01 * (s + 2), 0.02) for s in range(3)]
    text = study.report("equal_compute", rows)
    half = 4.303 * 0.01 / 3 ** 0.5
    cell = f"+0.030 [{0.03 - half:+.3f}, {0.03 + half:+.3f}]"
    assert cell in text and cell + " (not significant)" not in text  # the interval excludes 0
    rows[3]["ARC_ref"] = 0.85  # differences -0.05, 0.03, 0.04: the interval holds 0
    assert "(not significant)" in study.report("equal_compute", rows)
    assert "-0.980 [-0.980, -0.980]" in text  # every seed the same DE difference: a zero-width interval


def test_a_finished_run_with_other_options_is_refused(tmp_path):
    a = args(out=str(tmp_path))
    opts = study.run_options(a, {})
    done = tmp_path / "equal_compute" / "seed0" / "coco"
    done.mkdir(parents=True)
    (done / "metrics.json").write_text(json.dumps({"meta": {"config": {**opts, "seed": 0}}, "final": {}}))
    assert study.train(a, "coco", 0, opts, None)["meta"]["config"]["seed"] == 0  # equal options: reused
    with pytest.raises(SystemExit, match=r"other options: optim.lr=0\.001 \(now 0\.5\)"):
        study.train(a, "coco", 0, {**opts, "optim.lr": 0.5}, None)
    # recorded before model.tokenizer.grid existed: it ran as the default (8) does, not as 16
    older = {k: v for k, v in opts.items() if k != "model.tokenizer.grid"}
    (done / "metrics.json").write_text(json.dumps({"meta": {"config": {**older, "seed": 0}}, "final": {}}))
    assert study.train(a, "coco", 0, opts, None)["meta"]["config"]["seed"] == 0
    with pytest.raises(SystemExit, match=r"model.tokenizer.grid=8 \(now 16\)"):
        study.train(a, "coco", 0, {**opts, "model.tokenizer.grid": 16}, None)


def test_a_run_recorded_from_another_data_dir_is_the_same_run(tmp_path):
    """--data-dir is a location: a run trained on /abs/data/<name> stands for one asked on
    data/<name>; another dataset name does not."""
    a = args(out=str(tmp_path), study="metaworld_local50_ctx2k2_zero_dec", steps=7000)
    control, runs = study.STUDIES[a.study]
    opts = study.run_options(a, runs[control])
    assert opts["data.name"] == "data/metaworld_explore50"
    done = tmp_path / a.study / "seed1" / "baseline"
    done.mkdir(parents=True)
    elsewhere = {**opts, "seed": 1, "data.name": "/work/main/data/metaworld_explore50", "data.dir": "/work/main/data"}
    (done / "metrics.json").write_text(json.dumps({"meta": {"config": elsewhere}, "final": {"x": 4}}))
    assert study.train(a, "baseline", 1, opts, None)["final"] == {"x": 4}
    (done / "metrics.json").write_text(json.dumps({"meta": {"config": {**elsewhere, "data.name": "/d/metaworld_r2n01"}}}))
    with pytest.raises(SystemExit, match="data.name='metaworld_r2n01' \\(now 'metaworld_explore50'\\)"):
        study.train(a, "baseline", 1, opts, None)


def test_a_run_of_another_study_under_the_same_out_is_linked_in(tmp_path):
    a = args(out=str(tmp_path), study="metaworld_local50_ctx2k2_nozero")
    opts = study.run_options(a, {"optim.lr": 0.002})
    twin = tmp_path / "metaworld_local50_ctx2k2" / "seed1" / "coco"
    twin.mkdir(parents=True)
    (twin / "metrics.json").write_text(json.dumps({"meta": {"config": {**opts, "seed": 1}}, "final": {"x": 3}}))
    # other options, or another seed: nothing to reuse, so the recipe would run (it cannot here)
    assert study.same_run_elsewhere(a, 1, {**opts, "seed": 1, "optim.lr": 0.003}) is None
    assert study.same_run_elsewhere(a, 0, {**opts, "seed": 0}) is None
    done = study.train(a, "coco", 1, opts, None)
    assert done["final"] == {"x": 3}
    linked = tmp_path / "metaworld_local50_ctx2k2_nozero" / "seed1" / "coco"
    assert linked.is_symlink() and linked.resolve() == twin.resolve()
    assert study.train(a, "coco", 1, opts, None)["final"] == {"x": 3}  # now its own run, through the link
    # a link is never the source of another link (the real folder is)
    b = args(out=str(tmp_path), study="metaworld_local50_ctx2k2_nomirror")
    assert study.same_run_elsewhere(b, 1, {**opts, "seed": 1}) == twin


def test_results_record_is_a_finished_run_and_gets_each_finished_run(tmp_path, monkeypatch):
    """--results: a run recorded there is not trained again (and a record of other options is
    refused); a run finished under --out is copied there."""
    monkeypatch.setattr(study.subprocess, "run", lambda *a, **k: pytest.fail("a recorded run was trained"))
    a = args(out=str(tmp_path / "out"), results=str(tmp_path / "results"))
    opts = study.run_options(a, {})
    record = tmp_path / "results" / "equal_compute" / "seed2" / "coco" / "metrics.json"
    record.parent.mkdir(parents=True)
    record.write_text(json.dumps({"meta": {"config": {**opts, "seed": 2}}, "final": {"x": 1}}))
    assert study.train(a, "coco", 2, opts, None)["final"] == {"x": 1}
    with pytest.raises(SystemExit, match=r"other options: optim.lr=0\.001 \(now 0\.5\)"):
        study.train(a, "coco", 2, {**opts, "optim.lr": 0.5}, None)
    done = tmp_path / "out" / "equal_compute" / "seed0" / "coco"
    done.mkdir(parents=True)
    (done / "metrics.json").write_text(json.dumps({"meta": {"config": {**opts, "seed": 0}}, "final": {"x": 5}}))
    study.train(a, "coco", 0, opts, None)
    copied = tmp_path / "results" / "equal_compute" / "seed0" / "coco" / "metrics.json"
    assert json.loads(copied.read_text())["final"] == {"x": 5}


def test_an_unfinished_run_resumes_from_its_saved_state_and_only_with_its_options(tmp_path, monkeypatch):
    """A run folder with a saved train state and no metrics.json: the recipe is started again
    with resume=true and save_every (never linked to a twin), unless the state's options differ."""
    a = args(out=str(tmp_path))
    opts = study.run_options(a, {})
    assert opts["resume"] is True and opts["save_every"] == study.SAVE_EVERY > 0
    cut = tmp_path / "equal_compute" / "seed0" / "coco"
    (cut / "train_state").mkdir(parents=True)
    (cut / "train_state" / "state.json").write_text(
        json.dumps({"step": 500, "history": [], "meta": {"config": {**opts, "seed": 0}}}))
    started = []

    def fake_recipe(cmd, **kw):
        started.append(cmd)
        (cut / "metrics.json").write_text(json.dumps({"meta": {"config": {**opts, "seed": 0}}, "final": {"x": 2}}))
        return argparse.Namespace(returncode=0, stderr="")

    monkeypatch.setattr(study.subprocess, "run", fake_recipe)
    assert study.train(a, "coco", 0, opts, None)["final"] == {"x": 2}
    assert "resume=True" in started[0] and f"save_every={study.SAVE_EVERY}" in started[0]
    (cut / "metrics.json").unlink()
    with pytest.raises(SystemExit, match=r"unfinished run 'coco' seed 0 was started with other options: optim.lr=0\.001 \(now 0\.5\)"):
        study.train(a, "coco", 0, {**opts, "optim.lr": 0.5}, None)
    assert len(started) == 1


def test_report_of_another_evaluation_reads_the_file_beside_each_run(tmp_path, monkeypatch, capsys):
    """--report --evaluation FILE: the paired table of each run's FILE (here the mean-readout
    evaluation), not of its metrics.json; a run without the file is named and left out."""
    name = "metaworld_local50_ctx2k2_zero_dec"
    a = args(study=name, steps=7000, out=str(tmp_path / "out"), results=str(tmp_path / "results"))
    control, runs = study.STUDIES[name]
    # ARC_ref of the evaluation file: baseline 0.50, 0.51, 0.52; CoCo 0.52, 0.54, 0.56 -> differences
    # 0.02, 0.03, 0.04: mean 0.03, sd 0.01, half-width 4.303 * 0.01 / sqrt(3)
    for seed in range(3):
        for i, (label, opts) in enumerate(runs.items()):
            folder = study.run_folder(a.results, name, label, seed)
            folder.mkdir(parents=True)
            final = {"ARC_ref": 0.1, "ARC_inv": 0.1, "DE": 1.0, "PSNR": 20.0}
            meta = {"config": {**study.run_options(a, opts), "seed": seed}, "steps": 7000, "train_seconds": 1.0}
            (folder / "metrics.json").write_text(json.dumps({"meta": meta, "final": final}))
            if seed < 2 or i == 0:
                ev = {"ARC_ref": 0.5 + 0.01 * seed + i * (0.02 + 0.01 * seed), "ARC_inv": -0.4, "DE": 0.7 - 0.1 * i,
                      "PSNR": 26.0}
                (folder / "eval_readout_mean.json").write_text(json.dumps({"metrics": ev}))
    coco_seed2 = study.run_folder(a.results, name, "coco, no mirror term", 2) / "eval_readout_mean.json"
    argv = ["paired_study.py", "--study", name, "--steps", "7000", "--seeds", "0", "1", "2", "--report",
            "--out", a.out, "--results", a.results, "--evaluation", "eval_readout_mean.json"]
    monkeypatch.setattr(study.sys, "argv", argv)
    study.main()
    printed = capsys.readouterr().out
    assert "'coco, no mirror term' seed 2: finished, but no eval_readout_mean.json" in printed
    coco_seed2.write_text(json.dumps({"metrics": {"ARC_ref": 0.56, "ARC_inv": -0.4, "DE": 0.6, "PSNR": 26.0}}))
    study.main()
    text = (tmp_path / "out" / f"{name}_eval_readout_mean.md").read_text()
    half = 4.303 * 0.01 / 3 ** 0.5
    assert f"+0.030 [{0.03 - half:+.3f}, {0.03 + half:+.3f}]" in text
    assert "-0.100 [-0.100, -0.100]" in text  # DE: the same difference on every seed
    assert "| baseline | 0,1,2 | 7000 | 1 | 0.510 | -0.400 | 0.700 | 26.000 |" in text  # not metrics.json's 0.1
    monkeypatch.setattr(study.sys, "argv", [x for x in argv if x != "--report"])
    with pytest.raises(SystemExit, match="give --report"):
        study.main()


@pytest.mark.parametrize("name", list(study.STUDIES))
def test_every_run_differs_from_its_control_after_the_defaults(name):
    """A run whose options only restate the main job's defaults would train the control
    again (a cycle variant without lambda_cyc > 0 does, since the default is 0)."""
    control, runs = study.STUDIES[name]
    a = args(study=name)
    base = study.run_options(a, runs[control])
    for label, opts in runs.items():
        if label != control:
            assert study.differing(study.run_options(a, opts), base), label
    if name == "cycle":
        for label, opts in runs.items():
            assert (study.run_options(a, opts)["loss.lambda_cyc"] > 0) == (label != control), label


def test_metaworld_study_reads_the_data_dir_and_reports_the_delta_metrics_only():
    opts = study.run_options(args(study="metaworld", data_dir="/d"), study.STUDIES["metaworld"][1]["coco"])
    assert opts["data.name"] == "/d/metaworld" and opts["eval.horizon"] == 4
    rows = [{k: v for k, v in fake_row(label, s, arc, 1.0).items() if not k.startswith(("ARC_left", "ARC_right", "ARC_f"))}
            for label, arc in (("baseline", 0.2), ("coco", 0.5)) for s in range(2)]
    text = study.report("metaworld", rows)
    assert "ARC_left" not in text and "ΔARC_ref" in text and "+0.300" in text


def test_the_shared_tokenizer_is_trained_alone_and_reused_by_a_run(tmp_path, ssmb_root):
    import torch

    from coco_rl.cli import flatten, set_options
    from coco_rl.models import load_checkpoint
    from coco_rl.training import TrainConfig

    a = args(out=str(tmp_path / "study"), data_dir=str(tmp_path))
    opts = flatten(set_options(TrainConfig.debug(), {"data.name": str(ssmb_root), "tokenizer.steps": 3}))
    target = tmp_path / "study" / "tokenizer"
    target.parent.mkdir()
    threads = torch.get_num_threads()
    study.train_shared_tokenizer(a, 7, opts, target)
    assert torch.get_num_threads() == threads  # restored for the caller
    assert not (tmp_path / "study" / ".tokenizer_job").exists()
    tok = load_checkpoint(target)
    meta = json.loads((target / "config.json").read_text())
    assert meta["training"]["tokenizer_steps"] == 3
    # a run given that tokenizer loads it instead of training one; another seed trains another
    from coco_rl.training.trainer import train_tokenizer_only

    again = set_options(TrainConfig(), {**opts, "out": str(tmp_path / "run"), "tokenizer.init": str(target)})
    assert train_tokenizer_only(again) == target and not (tmp_path / "run" / "tokenizer").exists()
    fresh = load_checkpoint(train_tokenizer_only(set_options(again, {"tokenizer.init": "", "out": str(tmp_path / "b")})))
    assert any(not torch.equal(v, fresh.tokenizer.state_dict()[k]) for k, v in tok.tokenizer.state_dict().items())
    reused = load_checkpoint(train_tokenizer_only(set_options(again, {"tokenizer.init": "", "out": str(tmp_path / "b")})))
    for k, v in fresh.tokenizer.state_dict().items():  # the second call reused <out>/tokenizer
        assert torch.equal(v, reused.tokenizer.state_dict()[k]), k


def test_a_shared_tokenizer_of_another_architecture_is_refused(tmp_path):
    from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint

    tok = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)), tmp_path / "tokenizer")
    grid8 = study.run_options(args(study="metaworld"), study.STUDIES["metaworld"][1]["coco"])
    study.check_shared_tokenizer(tok, grid8)  # the same architecture: fine
    grid16 = study.run_options(args(study="metaworld_grid16"), study.STUDIES["metaworld_grid16"][1]["coco"])
    with pytest.raises(SystemExit, match=r"'grid': 8.*'grid': 16.*its own --out"):
        study.check_shared_tokenizer(tok, grid16)

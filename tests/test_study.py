"""benchmarks/study.py (the study runner) and study_report.py (the paired report): cells and
their options, finding, refusing, resuming, linking and recording runs, and the report's
numbers by hand and on the committed records (expected values from the scripts this runner
replaced, run on the same records)."""

import argparse
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import study  # noqa: E402
import study_recipes  # noqa: E402
import study_report  # noqa: E402

TRAIN = study_recipes.RECIPES["train_worldmodel"]
TASK = "button-press-topdown-wall"


def runner(name, tmp_path, results=(), folder=study.DEFINITIONS, **kw):
    return study.Runner(study.load_study(name, folder), tmp_path / "out", tuple(map(str, results)), **kw)


def cell_of(todo, label, seed=0, task=None):
    return next(c for c in todo if c.label == label and c.seed == seed and c.task == task)


def write_metrics(folder: Path, config: dict, final=None, **meta):
    folder.mkdir(parents=True, exist_ok=True)
    body = {"meta": {"config": config, "steps": config.get("steps"), "train_seconds": 1.0, **meta},
            "final": final or {"ARC_ref": 0.1, "ARC_inv": 0.1, "DE": 1.0, "PSNR": 20.0}}
    (folder / "metrics.json").write_text(json.dumps(body))


def define(tmp_path, name, text):
    folder = tmp_path / "studies"
    folder.mkdir(exist_ok=True)
    (folder / f"{name}.toml").write_text(text)
    return folder


# ------------------------------------------------------------------ definitions and cells
def test_every_definition_loads_and_every_compared_run_differs_from_its_reference():
    """A run whose options only restate its reference's would measure nothing (a cycle
    variant without lambda_cyc > 0 would train the control again, the default being 0)."""
    names = study.study_names()
    assert {"equal_compute", "metaworld_local50_ctx2k2_zero", "controllability", "warmstart", "mbpo",
            "mbpo_drq_std5k", "planning", "planning_metaworld"} <= set(names)
    for name in names:
        s = study.load_study(name)
        if s.recipe != "train_worldmodel":
            continue
        todo = study.cells(s, seeds=[0], ratio=1.5)
        for a, b in s.comparisons():
            ca, cb = cell_of(todo, a), cell_of(todo, b)
            wa, wb = TRAIN.want(study_recipes.option_pairs(ca.options)), TRAIN.want(study_recipes.option_pairs(cb.options))
            assert TRAIN.differences(wa, wb) or ca.start_from != cb.start_from, (name, a, b)
    cycle = study.load_study("cycle")
    for c in study.cells(cycle, seeds=[0]):
        assert (TRAIN.want(study_recipes.option_pairs(c.options))["loss.lambda_cyc"] > 0) == (c.label != cycle.control)


def test_a_bad_definition_names_its_problem(tmp_path):
    folder = define(tmp_path, "bad", 'recipe = "train_worldmodel"\ncontrol = "x"\n[runs.a]\nloss = "coco"\n')
    with pytest.raises(SystemExit, match=r"\['x'\] named as a control.*\['a'\]"):
        study.load_study("bad", folder)
    (folder / "bad.toml").write_text('recipe = "train_worldmodel"\nrunz = 1\n[runs.a]\n')
    with pytest.raises(SystemExit, match=r"unknown keys \['runz'\]"):
        study.load_study("bad", folder)
    (folder / "bad.toml").write_text('recipe = "train_worldmodel"\n')
    with pytest.raises(SystemExit, match="at least one run"):
        study.load_study("bad", folder)
    (folder / "bad.toml").write_text('recipe = "nope"\n[runs.a]\n')
    with pytest.raises(SystemExit, match="recipe='nope'"):
        study.load_study("bad", folder)
    (folder / "bad.toml").write_text('recipe = "train_worldmodel"\n[runs."a b"]\n[runs.a_b]\n')
    with pytest.raises(SystemExit, match="share a folder"):
        study.load_study("bad", folder)
    (folder / "dotted.toml").write_text('recipe = "train_worldmodel"\n[options]\neval.horizon = 4\n'
                                        '[runs.a]\nloss.kind = "coco"\n"optim.lr" = 0.5\n')
    dotted = study.load_study("dotted", folder)  # TOML's dotted keys, bare or quoted, are option names
    assert dotted.options == {"eval.horizon": 4} and dotted.runs == {"a": {"loss.kind": "coco", "optim.lr": 0.5}}
    with pytest.raises(SystemExit, match="no study 'missing'"):
        study.load_study("missing", folder)


def test_equal_compute_control_gets_ratio_times_the_steps():
    s = study.load_study("equal_compute")
    todo = study.cells(s, seeds=[0], sets={"steps": "1000"}, ratio=1.37)
    assert cell_of(todo, "baseline").options["steps"] == 1370 and cell_of(todo, "coco").options["steps"] == "1000"
    from coco_rl.training import TrainConfig

    default = study.cells(s, seeds=[0], ratio=2.0)
    assert cell_of(default, "baseline").options["steps"] == 2 * TrainConfig.cpu().steps
    assert TRAIN.want(study_recipes.option_pairs(cell_of(default, "coco").options))["loss.kind"] == "coco"  # the main job's
    with pytest.raises(SystemExit, match="--ratio"):
        study.cells(s, seeds=[0])


def test_options_are_the_studys_then_set_then_the_runs_own(tmp_path):
    from coco_rl.cli import flatten
    from coco_rl.training import TrainConfig

    s = study.load_study("warmstart_weights")
    sets = {"loss.lambda_zero": "2", "loss.cf_fraction": "0.5"}
    c = cell_of(study.cells(s, seeds=[3], sets=sets), "coco, cf_fraction=0.25", 3)
    want = TRAIN.want(study_recipes.option_pairs(c.options))
    # by hand: the cpu preset, the study's options, the command line, then the run's own
    expected = {**flatten(TrainConfig.cpu()), "data.name": "small", "steps": 800, "eval.final_states": 600,
                "eval.every": 0, "tokenizer.steps": 1000, "loss.lambda_zero": 2.0, "loss.cf_fraction": 0.25,
                "loss.kind": "coco", "seed": 3}
    assert want == expected
    planning = study.load_study("planning")
    todo = study.cells(planning, seeds=[1], sets={"readout": "mean"}, variables={"models": "/m"})
    assert cell_of(todo, "coco", 1, "minigrid").options["checkpoint"] == "/m/seed1/coco/checkpoint"
    assert cell_of(todo, "coco", 1, "minigrid").options["readout"] == "mean"
    assert cell_of(todo, "true simulator", 1, "minigrid").options["readout"] == ""  # a world model's option only
    folder = define(tmp_path, "v", 'recipe = "plan_worldmodel"\n[runs.a]\ncheckpoint = "{nowhere}/x"\n')
    with pytest.raises(SystemExit, match="needs --var nowhere="):
        study.cells(study.load_study("v", folder))


def test_old_option_names_are_mapped_before_comparing():
    """A run recorded under the flat names (here a committed one) is the run of the dotted
    definition, and a difference is named by the dotted name."""
    record = ROOT / "benchmarks/results/paired/metaworld_local50_ctx2k2_zero/seed0/baseline/metrics.json"
    old = json.loads(record.read_text())["meta"]["config"]
    assert "copy_logit" in old and "loss" in old and not any("." in k for k in old)  # the flat names
    cell = _train_cell("metaworld_local50_ctx2k2_zero", "baseline", 0)
    assert cell.options["model.transformer.copy_logit"] == 6.0 and cell.options["loss.kind"] == "baseline"
    want = TRAIN.want(study_recipes.option_pairs(cell.options))
    assert TRAIN.differences(old, want) == ""
    assert TRAIN.differences({**old, "copy_logit": 0.0}, want) == "model.transformer.copy_logit=0.0 (now 6.0)"
    assert TRAIN.differences({**old, "tokenizer_steps": 5}, want) == "tokenizer.steps=5 (now 2000)"


# ------------------------------------------------------------------ finding and refusing runs
def _train_cell(name="equal_compute", label="coco", seed=0, **sets):
    s = study.load_study(name)
    return cell_of(study.cells(s, seeds=[seed], sets=sets, ratio=1.5), label, seed)


def test_a_finished_run_with_other_options_is_refused(tmp_path):
    r = runner("equal_compute", tmp_path)
    cell = _train_cell()
    opts = r.want(cell)
    write_metrics(r.out_folder(cell), opts)
    assert r.done(cell)["metrics"]["meta"]["config"]["seed"] == 0  # equal options: reused
    with pytest.raises(SystemExit, match=r"other options: optim\.lr=0\.001 \(now 0\.5\)"):
        r.done(_train_cell(**{"optim.lr": "0.5"}))
    # recorded before tokenizer_grid existed: it ran as the default (0) does, not as 16
    write_metrics(r.out_folder(cell), {k: v for k, v in opts.items() if k != "model.tokenizer.grid"})
    assert r.done(cell) is not None
    with pytest.raises(SystemExit, match=r"model\.tokenizer\.grid=8 \(now 16\)"):
        r.done(_train_cell(**{"model.tokenizer.grid": "16"}))


def test_a_run_recorded_from_another_data_dir_is_the_same_run(tmp_path):
    """The data folder is a location: a run trained on /abs/data/<name> stands for one asked on
    data/<name>; another dataset name does not."""
    r = runner("metaworld_local50_ctx2k2_zero_dec", tmp_path)
    cell = _train_cell("metaworld_local50_ctx2k2_zero_dec", "baseline", 1)
    assert cell.options["data.name"] == "data/metaworld_explore50"
    elsewhere = {**r.want(cell), "data.name": "/work/main/data/metaworld_explore50", "data.dir": "/work/main/data"}
    write_metrics(r.out_folder(cell), elsewhere, {"x": 4})
    assert r.done(cell)["metrics"]["final"] == {"x": 4}
    write_metrics(r.out_folder(cell), {**elsewhere, "data.name": "/d/metaworld_r2n01"})
    with pytest.raises(SystemExit, match="data.name='metaworld_r2n01' \\(now 'metaworld_explore50'\\)"):
        r.done(cell)


def test_a_warm_started_run_is_only_the_run_of_the_same_start(tmp_path):
    r = runner("warmstart", tmp_path)
    cell = cell_of(study.cells(r.study, seeds=[0]), "+ coco")
    assert cell.start_from == "pretrain: baseline" and cell.folder == "warmstart/seed0/plus_coco"
    record = study.make_record(cell, ["python"], {"meta": {"config": r.want(cell)}, "final": {}})
    study.write_json(r.out_folder(cell) / "record.json", record)
    assert r.done(cell) is not None
    with pytest.raises(SystemExit, match=r"from='pretrain: baseline' \(now '\+ baseline'\)"):
        r.done(study.replace(cell, start_from="+ baseline"))


def test_a_run_of_another_study_under_the_same_out_is_linked_in(tmp_path, monkeypatch):
    monkeypatch.setattr(study, "launch", lambda *a, **k: pytest.fail("a run of equal options was trained"))
    r = runner("metaworld_local50_ctx2k2_nozero", tmp_path)
    cell = _train_cell("metaworld_local50_ctx2k2_nozero", "coco", 1)
    twin = r.out / "metaworld_local50_ctx2k2" / "seed1" / "coco"
    write_metrics(twin, r.want(cell), {"x": 3})
    # other options, or another seed: nothing to reuse
    assert r.twin(_train_cell("metaworld_local50_ctx2k2_nozero", "coco", 1, **{"optim.lr": "0.003"})) is None
    assert r.twin(_train_cell("metaworld_local50_ctx2k2_nozero", "coco", 0)) is None
    assert r.run(cell)["metrics"]["final"] == {"x": 3}
    linked = r.out / "metaworld_local50_ctx2k2_nozero" / "seed1" / "coco"
    assert linked.is_symlink() and linked.resolve() == twin.resolve()
    assert r.run(cell)["metrics"]["final"] == {"x": 3}  # now its own run, through the link
    other = runner("metaworld_local50_ctx2k2_nomirror", tmp_path)
    assert other.twin(_train_cell("metaworld_local50_ctx2k2_nomirror", "coco", 1)) == twin  # never a link


def test_results_record_is_a_finished_run_and_gets_each_finished_run(tmp_path, monkeypatch):
    monkeypatch.setattr(study, "launch", lambda *a, **k: pytest.fail("a recorded run was trained"))
    r = runner("equal_compute", tmp_path, [tmp_path / "results"])
    cell2 = _train_cell(seed=2)
    write_metrics(tmp_path / "results" / cell2.folder, r.want(cell2), {"x": 1})
    assert r.run(cell2)["metrics"]["final"] == {"x": 1}
    with pytest.raises(SystemExit, match=r"other options: optim\.lr=0\.001 \(now 0\.5\); delete it or pick another --results"):
        r.run(_train_cell(seed=2, **{"optim.lr": "0.5"}))
    cell0 = _train_cell()
    write_metrics(r.out_folder(cell0), r.want(cell0), {"x": 5})
    r.run(cell0)
    copied = json.loads((tmp_path / "results" / "equal_compute" / "seed0" / "coco" / "record.json").read_text())
    assert copied["metrics"]["final"] == {"x": 5} and copied["format"] == study.FORMAT


def test_a_cell_runs_resumes_and_is_recorded_with_its_provenance(tmp_path, monkeypatch):
    """An unfinished run (a saved state, no metrics.json) is started again with resume=true and
    save_every, unless the state's options differ; the record carries the command, the
    commit, the machine, the options, the seed and the metrics."""
    r = runner("equal_compute", tmp_path, [tmp_path / "results"], threads=3)
    cell = _train_cell()
    cut = r.out_folder(cell)
    (cut / "train_state").mkdir(parents=True)
    (cut / "train_state" / "state.json").write_text(json.dumps({"step": 500, "meta": {"config": r.want(cell)}}))
    started = []

    def fake_recipe(cmd, env, log):
        started.append((cmd, env))
        write_metrics(cut, r.want(cell), {"x": 2})
        return argparse.Namespace(returncode=0)

    monkeypatch.setattr(study, "launch", fake_recipe)
    assert r.run(cell)["metrics"]["final"] == {"x": 2}
    cmd, env = started[0]
    assert "resume=true" in cmd and f"save_every={TRAIN.SAVE_EVERY}" in cmd and f"out={cut}" in cmd
    assert env["OMP_NUM_THREADS"] == "3" and cmd[1].endswith("recipes/train_worldmodel.py")
    record = json.loads((tmp_path / "results" / cell.folder / "record.json").read_text())
    assert record["command"][:2] == ["python", "recipes/train_worldmodel.py"] and "seed=0" in record["command"]
    assert record["seed"] == 0 and record["options"] == cell.options and record["label"] == "coco"
    assert set(record["machine"]) == {"platform", "python", "processor", "cpu_count", "torch", "summary"} and len(record["commit"]) >= 40
    assert record["metrics"]["final"] == {"x": 2}
    (cut / "metrics.json").unlink()
    (cut / "record.json").unlink()
    (tmp_path / "results" / cell.folder / "record.json").unlink()
    with pytest.raises(SystemExit, match=r"unfinished run 'coco' seed 0 was started with other options: optim\.lr=0\.001 \(now 0\.5\)"):
        r.run(_train_cell(**{"optim.lr": "0.5"}))
    assert len(started) == 1


def test_a_corrupt_record_is_named(tmp_path):
    r = runner("equal_compute", tmp_path)
    cell = _train_cell()
    r.out_folder(cell).mkdir(parents=True)
    (r.out_folder(cell) / "record.json").write_text("{not json")
    with pytest.raises(SystemExit, match="record.json"):
        r.done(cell)
    (r.out_folder(cell) / "record.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(SystemExit, match="not a study record"):
        r.done(cell)


# ------------------------------------------------------------------ the shared tokenizer
def test_the_shared_tokenizer_is_trained_alone_and_checked(tmp_path, ssmb_root):
    import torch

    from coco_rl.models import CoCoWorldModel, WorldModelConfig, load_checkpoint, save_checkpoint

    r = runner("equal_compute", tmp_path, data_dir=str(tmp_path))
    target = tmp_path / "out" / "tokenizer"
    threads = torch.get_num_threads()
    study_recipes.train_shared_tokenizer(r, ["preset=debug", f"data.name={ssmb_root}", "tokenizer.steps=3", "seed=7"], target)
    assert torch.get_num_threads() == threads  # restored for the caller
    assert not (tmp_path / "out" / ".tokenizer_job").exists()
    assert json.loads((target / "config.json").read_text())["training"]["tokenizer_steps"] == 3
    load_checkpoint(target)
    tok = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)), tmp_path / "tok")
    study_recipes.check_shared_tokenizer(tok, [])  # the cpu preset's tiny model: the same architecture
    with pytest.raises(SystemExit, match=r"'grid': 8.*'grid': 16.*its own --out"):
        study_recipes.check_shared_tokenizer(tok, ["model.tokenizer.grid=16"])


# ------------------------------------------------------------------ the report
def _rows(label, arcs, de=1.0, task=None):
    return [{"task": task, "label": label, "seed": s, "values": {"ARC_ref": a, "DE": de}} for s, a in enumerate(arcs)]


def test_report_gives_paired_intervals_by_hand():
    rows = _rows("baseline", [0.9] * 3) + _rows("coco", [0.92, 0.93, 0.94], de=0.02)
    # coco - baseline: ARC differences 0.02, 0.03, 0.04 (mean 0.03, sd 0.01, t_{.975,2} = 4.303)
    text = study_report.tables("t", study_report.summarise(rows, [("coco", "baseline")]))
    half = 4.303 * 0.01 / 3 ** 0.5
    cell = f"+0.030 [{0.03 - half:+.3f}, {0.03 + half:+.3f}]"
    assert cell in text and cell + " (not significant)" not in text  # the interval excludes 0
    assert "-0.980 [-0.980, -0.980]" in text  # every seed the same DE difference: a zero-width interval
    rows[3]["values"]["ARC_ref"] = 0.85  # differences -0.05, 0.03, 0.04: the interval holds 0
    assert "(not significant)" in study_report.tables("t", study_report.summarise(rows, [("coco", "baseline")]))
    one = study_report.summarise(_rows("baseline", [0.5]) + _rows("coco", [0.7]), [("coco", "baseline")])
    assert one["paired"] == [] and "0.700 (n=1)" in study_report.tables("t", one)  # no interval from one seed


def test_report_normalises_by_a_run_and_clips_rates():
    rows = [{"task": "minigrid", "label": lb, "seed": s, "values": {"success_rate": v}}
            for lb, vs in (("true simulator", [0.8, 0.6, 0.7]), ("baseline", [0.2, 0.3, 0.4]), ("coco", [0.4, 0.4, 0.6]),
                           ("random policy", [0.0, 0.0, 0.3]))
            for s, v in enumerate(vs)]
    summ = study_report.summarise(rows, [("coco", "baseline")], normalise="true simulator")
    ratio = {r["label"]: r["ratio"] for r in summ["normalised"]}
    assert ratio["true simulator"] == pytest.approx(1.0) and ratio["baseline"] == pytest.approx(0.9 / 2.1)
    d = summ["paired"][0]
    m = 0.5 / 3  # coco - baseline: 0.2, 0.1, 0.2
    sd = ((2 * (0.2 - m) ** 2 + (0.1 - m) ** 2) / 2) ** 0.5
    assert d["mean"] == pytest.approx(m) and d["high"] - d["mean"] == pytest.approx(4.303 * sd / 3**0.5)
    text = study_report.tables("p", summ, bounds=(0.0, 1.0))
    low = 0.3 - 4.303 * 0.1 / 3**0.5
    assert f"| minigrid | baseline | 0,1,2 | 0.300 [{low:.3f}, {0.6 - low:.3f}] |" in text
    # (0, 0, 0.3): mean 0.1, sd 0.1732, half-width 4.303 * 0.1732 / sqrt(3) = 0.430: printed from 0, not -0.330
    assert "| minigrid | random policy | 0,1,2 | 0.100 [0.000, 0.530] |" in text
    assert "| minigrid | random policy | 0,1,2 | 0.143 |" in text  # 0.3 / 2.1 of the simulator's successes


def _success_record(root: Path, study_name: str, method: str, seed: int, successes, task=TASK, **sets):
    s = study.load_study(study_name)
    cell = cell_of(study.cells(s, seeds=[seed], tasks=[task], sets=sets), method, seed, task)
    config = study_recipes.RECIPES["mbpo_metaworld"].want(study_recipes.option_pairs(cell.options)).to_dict()
    history = [{"frames": 10_000 * (i + 1), "success_rate": v} for i, v in enumerate(successes)]
    path = root / cell.folder / "metrics.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"frames": history[-1]["frames"], "history": history, "config": config}))
    return path


def test_success_report_by_hand(tmp_path):
    for seed, (drq, mbpo) in enumerate([((0.0, 0.9, 0.2), (0.5, 1.0, 1.0)), ((0.0, 1.0, 0.4), (0.2, 1.0, 1.0)),
                                        ((0.0, 0.0, 0.0), (0.2, 0.8, 1.0))]):
        _success_record(tmp_path / "rec", "mbpo", "drqv2", seed, drq)
        _success_record(tmp_path / "rec", "mbpo", "mbpo-baseline", seed, mbpo)
    summary = study.main(["report", "mbpo", "--tasks", TASK, "--at", "10000", "20000", "--mean-from", "20000",
                          "--results", str(tmp_path / "rec"), "--out", str(tmp_path / "out")])
    rows = {(r["label"], r["column"]): r for r in summary["table"]}
    assert rows[("drqv2", "success @ 20,000")]["mean"] == pytest.approx(1.9 / 3)
    assert rows[("mbpo-baseline", "success @ 10,000")]["mean"] == pytest.approx(0.3)
    # t-interval of (0.9, 1.0, 0.0): mean 0.633, sd 0.551, t(2) = 4.303 -> +-1.369, printed clipped
    assert rows[("drqv2", "success @ 20,000")]["high"] == pytest.approx(1.9 / 3 + 4.3027 * 0.5508 / 3 ** 0.5, abs=2e-3)
    assert rows[("drqv2", "success, mean 20,000-30,000")]["per_seed"] == pytest.approx({0: 0.55, 1: 0.7, 2: 0.0})
    text = (tmp_path / "out" / "mbpo.md").read_text()
    assert "| button-press-topdown-wall | drqv2 | 0,1,2 | 0.000 [0.000, 0.000] | 0.633 [0.000, 1.000] |" in text
    paired = {(r["a"], r["b"], r["column"]): r for r in summary["paired"]}
    assert paired[("mbpo-baseline", "drqv2", "success @ 10,000")]["mean"] == pytest.approx(0.3)
    assert paired[("mbpo-baseline", "drqv2", "success @ 20,000")]["mean"] == pytest.approx((0.1 + 0.0 + 0.8) / 3)
    assert (tmp_path / "out" / "mbpo.png").is_file()
    with pytest.raises(SystemExit, match="--mean-from 40000: must lie in"):
        study.main(["report", "mbpo", "--mean-from", "40000", "--results", str(tmp_path / "rec"), "--out", str(tmp_path / "o")])


def test_success_records_other_options_stop_and_later_folders_lend(tmp_path, monkeypatch):
    """The first --results folder's record of other options stops, naming them; a later
    folder's lends its cells of equal options (DrQ-v2 reads no world-model option) and is
    passed over otherwise."""
    monkeypatch.setattr(study, "launch", lambda *a, **k: pytest.fail("a recorded run was started"))
    _success_record(tmp_path / "mine", "mbpo", "drqv2", 0, [0.1, 0.2, 0.3], demos="0")
    with pytest.raises(SystemExit, match=r"other options: demos=0 there, 5 here"):
        study.main(["report", "mbpo", "--tasks", TASK, "--seeds", "0", "--results", str(tmp_path / "mine"),
                    "--out", str(tmp_path / "out")])
    _success_record(tmp_path / "other", "mbpo", "drqv2", 0, [0.1, 0.2, 0.75])
    s = study.load_study("mbpo_recipe")
    r = study.Runner(s, tmp_path / "out", (str(tmp_path / "new"), str(tmp_path / "other")))
    cell = cell_of(study.cells(s, seeds=[0], tasks=[TASK]), "drqv2", 0, TASK)
    assert r.run(cell)["metrics"]["history"][-1]["success_rate"] == 0.75  # lent: not run
    copied = json.loads((tmp_path / "new" / cell.folder / "record.json").read_text())
    assert copied["metrics"]["history"][-1]["success_rate"] == 0.75
    coco = cell_of(study.cells(s, seeds=[0], tasks=[TASK]), "mbpo-coco", 0, TASK)
    _success_record(tmp_path / "other", "mbpo", "mbpo-coco", 0, [0.1, 0.2, 0.3])  # another world model
    assert r.done(coco) is None  # passed over: this study's cell is still to run


def test_versus_pairs_each_run_with_its_cells_in_another_study(tmp_path, monkeypatch):
    for seed, (a, b) in enumerate([((0.5, 0.9, 1.0), (0.0, 0.3, 0.3)), ((0.4, 0.7, 1.0), (0.1, 0.7, 0.7)),
                                   ((0.6, 1.0, 1.0), (0.0, 0.2, 0.2))]):
        _success_record(tmp_path / "new", "mbpo_drq_std5k", "drqv2", seed, a)
        _success_record(tmp_path / "old", "mbpo", "drqv2", seed, b)
    s = study.load_study("mbpo_drq_std5k")
    other = study.load_study("mbpo")
    monkeypatch.setattr(study, "load_study", lambda name, folder=study.DEFINITIONS: (
        study.replace(other, results=(str(tmp_path / "old"),)) if name == "mbpo" else s))
    summary = study.main(["report", "mbpo_drq_std5k", "--tasks", TASK, "--at", "10000", "20000",
                          "--results", str(tmp_path / "new"), "--out", str(tmp_path / "out")])
    rows = {(r["label"], r["column"]): r["mean"] for r in summary["table"]}
    assert rows[("drqv2 @ mbpo", "success @ 20,000")] == pytest.approx(1.2 / 3)
    assert rows[("drqv2", "success @ 10,000")] == pytest.approx(0.5)
    paired = {(r["a"], r["b"], r["column"]): r for r in summary["paired"]}
    # differences 0.6, 0.0, 0.8 at 20k: mean 0.467, sd 0.416, t(2) = 4.303
    r = paired[("drqv2", "drqv2 @ mbpo", "success @ 20,000")]
    assert r["mean"] == pytest.approx(1.4 / 3) and r["high"] - r["mean"] == pytest.approx(4.3027 * 0.41633 / 3**0.5, abs=2e-3)
    assert "drqv2 − drqv2 @ mbpo" in (tmp_path / "out" / "mbpo_drq_std5k.md").read_text()


def test_report_of_another_evaluation_reads_the_file_beside_each_run(tmp_path, capsys):
    name = "metaworld_local50_ctx2k2_zero_dec"
    s = study.load_study(name)
    r = study.Runner(s, tmp_path / "out", (str(tmp_path / "results"),))
    # ARC_ref of the evaluation file: baseline 0.50, 0.51, 0.52; CoCo 0.52, 0.54, 0.56 -> differences
    # 0.02, 0.03, 0.04: mean 0.03, sd 0.01, half-width 4.303 * 0.01 / sqrt(3)
    for cell in study.cells(s):
        i = list(s.runs).index(cell.label)
        folder = tmp_path / "results" / cell.folder
        write_metrics(folder, r.want(cell))
        if cell.seed < 2 or i == 0:
            ev = {"ARC_ref": 0.5 + 0.01 * cell.seed + i * (0.02 + 0.01 * cell.seed), "ARC_inv": -0.4, "DE": 0.7 - 0.1 * i,
                  "PSNR": 26.0}
            (folder / "eval_readout_mean.json").write_text(json.dumps({"metrics": ev}))
    argv = ["report", name, "--out", str(tmp_path / "out"), "--results", str(tmp_path / "results"),
            "--evaluation", "eval_readout_mean.json"]
    study.main(argv)
    assert "'coco, no mirror term' seed 2: finished, but no eval_readout_mean.json" in capsys.readouterr().out
    coco2 = tmp_path / "results" / f"{name}/seed2/coco__no_mirror_term/eval_readout_mean.json"
    coco2.write_text(json.dumps({"metrics": {"ARC_ref": 0.56, "ARC_inv": -0.4, "DE": 0.6, "PSNR": 26.0}}))
    study.main(argv)
    text = (tmp_path / "out" / f"{name}_eval_readout_mean.md").read_text()
    half = 4.303 * 0.01 / 3 ** 0.5
    assert f"+0.030 [{0.03 - half:+.3f}, {0.03 + half:+.3f}]" in text
    assert "-0.100 [-0.100, -0.100]" in text  # DE: the same difference on every seed
    assert "| baseline | 0,1,2 | 0.510 [" in text  # the evaluation file's, not metrics.json's 0.1
    with pytest.raises(SystemExit, match="use the report command"):
        study.main(["run", *argv[1:]])


def test_planning_cells_refuse_other_options_and_ignore_unread_ones(tmp_path):
    s = study.load_study("planning")
    r = study.Runner(s, tmp_path / "out")
    sim = cell_of(study.cells(s, seeds=[0], sets={"episodes": "3", "readout": "mean"}), "true simulator", 0, "minigrid")
    assert r.out_folder(sim) == tmp_path / "out" / "planning" / "minigrid" / "true_simulator" / "seed0"
    old = r.want(sim)
    folder = r.out_folder(sim)
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({"config": {**old, "horizon": 5}, "summary": {}}))
    with pytest.raises(SystemExit, match=r"horizon=5 \(now 4\)"):
        r.done(sim)
    # an option MiniGrid never reads (MetaWorld's step limit) is not a difference
    (folder / "results.json").write_text(json.dumps({"config": {**old, "max_steps": 50}, "summary": {"x": 1}}))
    assert r.done(sim)["metrics"]["summary"] == {"x": 1}
    # a cell recorded while the retired planner options existed: the same cell where they were off
    retired_off = {"blur": 0.0, "moves_only": False, "remember_stays": False, "avoid_stays": False}
    (folder / "results.json").write_text(json.dumps({"config": {**old, **retired_off}, "summary": {"x": 3}}))
    assert r.done(sim)["metrics"]["summary"] == {"x": 3}
    (folder / "results.json").write_text(json.dumps({"config": {**old, **retired_off, "avoid_stays": True}}))
    with pytest.raises(SystemExit, match=r"avoid_stays=True \(now None\)"):
        r.done(sim)
    coco = cell_of(study.cells(s, seeds=[0], variables={"models": str(tmp_path / "none")}), "coco", 0, "minigrid")
    with pytest.raises(SystemExit, match="run 'coco' seed 0: checkpoint=.*none/seed0/coco/checkpoint: no such checkpoint"):
        r.want(coco)
    mw = study.load_study("planning_metaworld")
    assert "true simulator" not in mw.runs
    todo = study.cells(mw, seeds=[0], tasks=["plate-slide"])
    assert cell_of(todo, "random policy", 0, "plate-slide").folder == "plate-slide/random_policy/seed0"


# ------------------------------------------------------------------ the committed records
def _report(name, tmp_path, *extra):
    return study.main(["report", name, "--out", str(tmp_path / "out"), *extra])


def _paired_text(summary, a, b, column):
    from coco_rl.evaluation.stats import format_difference

    return format_difference(next(r for r in summary["paired"] if (r["a"], r["b"], r["column"]) == (a, b, column)))


def test_the_committed_paired_records_give_the_old_scripts_numbers(tmp_path):
    """The strings below are what benchmarks/paired_study.py --report printed on these records
    (its last version, run before this runner replaced it)."""
    summary = _report("metaworld_local50_ctx2k2_zero", tmp_path)
    got = [_paired_text(summary, "coco, no mirror term", "baseline", c) for c in ("ARC_ref", "ARC_inv", "DE", "PSNR")]
    assert got == ["-0.003 [-0.006, +0.001] (not significant)", "+0.003 [-0.005, +0.011] (not significant)",
                   "-0.114 [-0.150, -0.079]", "+0.008 [-0.043, +0.058] (not significant)"]
    means = {(r["label"], r["column"]): r["mean"] for r in summary["table"]}
    assert round(means[("baseline", "ARC_ref")], 3) == 0.471 and round(means[("baseline", "train_seconds")]) == 3777
    summary = _report("metaworld_local50_ctx2k2_zero_dec", tmp_path)
    got = [_paired_text(summary, "coco, no mirror term", "baseline", c) for c in ("ARC_ref", "ARC_inv", "DE", "PSNR")]
    assert got == ["+0.001 [-0.017, +0.018] (not significant)", "+0.006 [+0.003, +0.010]",
                   "-0.111 [-0.158, -0.065]", "+0.048 [-0.111, +0.206] (not significant)"]
    summary = _report("metaworld_local50_ctx2k2_zero", tmp_path, "--evaluation", "eval_readout_mean.json")
    got = [_paired_text(summary, "coco, no mirror term", "baseline", c) for c in ("ARC_ref", "ARC_inv", "DE", "PSNR")]
    assert got == ["-0.001 [-0.015, +0.012] (not significant)", "+0.003 [-0.008, +0.013] (not significant)",
                   "-0.139 [-0.161, -0.117]", "+0.011 [-0.090, +0.111] (not significant)"]
    summary = _report("metaworld_local50_ctx2k2_zero", tmp_path, "--set", "steps=10000",
                      "--results", str(ROOT / "benchmarks" / "results" / "paired_10000"))
    assert [(r["label"], r["seed"]) for r in summary["rows"]] == [("baseline", 2)]
    assert round(summary["rows"][0]["values"]["DE"], 3) == 0.814
    with pytest.raises(SystemExit, match=r"steps=8000 \(now 10000\)"):  # the 8000-step records are other runs
        _report("metaworld_local50_ctx2k2_zero", tmp_path, "--set", "steps=10000")


def test_the_committed_mbpo_records_give_the_old_scripts_numbers(tmp_path):
    """What benchmarks/mbpo.py --report printed on these records (--mean-from 20000; the
    recipe study with mbpo's DrQ-v2 cells lent; std_frames=5000 --versus mbpo)."""
    summary = _report("mbpo", tmp_path, "--mean-from", "20000")
    cases = {("button-press-topdown-wall", "mbpo-coco", "mbpo-baseline", "success @ 20,000"): "-0.033 [-0.550, +0.484] (not significant)",
             ("button-press-topdown-wall", "mbpo-coco", "drqv2", "success, mean 20,000-30,000"): "-0.139 [-0.837, +0.559] (not significant)",
             ("button-press-topdown-wall", "mbpo-baseline", "drqv2", "success @ 30,000"): "+0.067 [-1.054, +1.187] (not significant)",
             ("plate-slide", "mbpo-coco", "drqv2", "success @ 30,000"): "-0.233 [-1.032, +0.565] (not significant)",
             ("plate-slide", "mbpo-baseline", "drqv2", "success, mean 20,000-30,000"): "-0.139 [-0.530, +0.252] (not significant)"}
    from coco_rl.evaluation.stats import format_difference

    found = {(r["task"], r["a"], r["b"], r["column"]): format_difference(r) for r in summary["paired"]}
    assert {k: found[k] for k in cases} == cases and len(found) == 24
    summary = _report("mbpo_recipe", tmp_path)
    found = {(r["a"], r["b"], r["column"]): format_difference(r) for r in summary["paired"]}
    assert found[("mbpo-coco", "mbpo-baseline", "success @ 10,000")] == "-0.200 [-1.061, +0.661] (not significant)"
    assert found[("mbpo-baseline", "drqv2", "success @ 10,000")] == "+0.033 [-1.335, +1.402] (not significant)"
    summary = _report("mbpo_drq_std5k", tmp_path)
    found = {(r["task"], r["a"], r["b"], r["column"]): format_difference(r) for r in summary["paired"]}
    assert found[("button-press-topdown-wall", "drqv2", "drqv2 @ mbpo", "success @ 30,000")] == \
        "+0.333 [-0.426, +1.092] (not significant)"
    assert found[("plate-slide", "drqv2", "drqv2 @ mbpo", "success, mean 20,000-30,000")] == \
        "+0.289 [-0.386, +0.963] (not significant)"
    means = {(r["task"], r["label"], r["column"]): r["mean"] for r in summary["table"]}
    assert round(means[("plate-slide", "drqv2", "success @ 30,000")], 2) == 0.63


def test_the_planning_study_runs_the_documented_cpu_planner():
    """Categorical CEM, 64 samples x horizon 4 x 2 iterations, 8 elites (fits 2 CPU cores);
    VP²'s settings with --set preset=vp2, another horizon with --set horizon=5."""
    s = study.load_study("planning")
    plan = study_recipes.RECIPES["plan_worldmodel"]
    want = plan.want(study_recipes.option_pairs(cell_of(study.cells(s, seeds=[0]), "true simulator", 0, "minigrid").options))
    assert (want["planner"], want["samples"], want["horizon"], want["iterations"], want["elites"]) == ("cem", 64, 4, 2, 8)
    vp2 = cell_of(study.cells(s, seeds=[0], sets={"preset": "vp2", "horizon": "5"}), "random policy", 0, "minigrid")
    want = plan.want(study_recipes.option_pairs(vp2.options))
    assert (want["samples"], want["iterations"], want["elites"], want["horizon"]) == (200, 3, 10, 5)


def test_a_selection_keeps_what_its_runs_start_from_and_a_failed_cell_is_named(tmp_path, monkeypatch):
    s = study.load_study("warmstart_strong")
    labels = {c.label for c in study.cells(s, labels=["++ coco"])}
    # its reference, its start and the start's start
    assert labels == {"++ coco", "++ baseline", "+ baseline", "pretrain: baseline"}
    def failing(cmd, env, log):
        log.write_text("boom")
        return argparse.Namespace(returncode=1)

    monkeypatch.setattr(study, "launch", failing)
    r = runner("mbpo", tmp_path, keep_going=True)
    todo = study.cells(r.study, seeds=[0], tasks=[TASK], labels=["drqv2"])
    with pytest.raises(SystemExit, match=r"(?s)1 cell\(s\) failed.*'drqv2' seed 0 button-press-topdown-wall:.*boom"):
        r.run_all(todo)
    r.keep_going = False
    with pytest.raises(RuntimeError, match="failed \\(exit 1\\)"):
        r.run_all(todo)


def test_a_real_cell_runs_once_and_is_recorded(tmp_path, monkeypatch):
    """The recipe itself (plan_worldmodel, the random policy, one debug episode): the record
    holds its results and provenance, and a second run of the study finds the cell done."""
    argv = ["run", "planning", "--runs", "random policy", "--seeds", "0", "--set", "preset=debug", "episodes=1",
            "strips=0", "--out", str(tmp_path / "out"), "--results", str(tmp_path / "rec")]
    study.main(argv)
    record = json.loads((tmp_path / "rec" / "minigrid" / "random_policy" / "seed0" / "record.json").read_text())
    assert record["metrics"]["summary"]["episodes"] == 1 and record["metrics"]["config"]["checkpoint"] == "random"
    assert record["command"][:3] == ["python", "recipes/plan_worldmodel.py", "preset=debug"]
    assert record["options"]["episodes"] == "1" and record["seed"] == 0 and record["machine"]["cpu_count"] >= 1
    monkeypatch.setattr(study, "launch", lambda *a: pytest.fail("a recorded cell was run again"))
    summary = study.main(argv)
    assert [(r["label"], r["seed"]) for r in summary["rows"]] == [("random policy", 0)]
    assert summary["rows"][0]["values"]["success_rate"] == record["metrics"]["summary"]["success_rate"]

"""benchmarks/mbpo.py --report on hand-made run folders: means, intervals clipped to [0, 1],
the paired differences."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("mbpo_bench", ROOT / "benchmarks" / "mbpo.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

TASK = "button-press-topdown-wall"


def _run(out: Path, method: str, seed: int, successes: list[float]) -> None:
    path = bench.run_dir(out, TASK, method, seed)
    path.mkdir(parents=True)
    history = [{"frames": 10_000 * (i + 1), "success_rate": s} for i, s in enumerate(successes)]
    (path / "metrics.json").write_text(json.dumps({"frames": history[-1]["frames"], "history": history}))


def test_report_by_hand(tmp_path, capsys):
    for seed, (drq, mbpo) in enumerate([((0.0, 0.9), (0.5, 1.0)), ((0.0, 1.0), (0.2, 1.0)), ((0.0, 0.0), (0.2, 0.8))]):
        _run(tmp_path, "drqv2", seed, list(drq))
        _run(tmp_path, "mbpo-baseline", seed, list(mbpo))
    summary = bench.main(["--report", "--out", str(tmp_path), "--tasks", TASK, "--at", "10000", "20000"])
    rows = {(r["method"], r["frames"]): r for r in summary["table"]}
    assert rows[("drqv2", 20_000)]["mean"] == pytest.approx(1.9 / 3)
    assert rows[("mbpo-baseline", 10_000)]["mean"] == pytest.approx(0.3)
    # t-interval of (0.9, 1.0, 0.0): mean 0.633, sd 0.551, t(2) = 4.303 -> +-1.369, printed clipped
    assert rows[("drqv2", 20_000)]["high"] == pytest.approx(1.9 / 3 + 4.3027 * 0.5508 / 3 ** 0.5, abs=2e-3)
    text = (tmp_path / "summary.md").read_text()
    assert "0.63 [0.00, 1.00] (n=3; per seed 0.9 / 1.0 / 0.0)" in text
    paired = {(r["a"], r["b"], r["frames"]): r for r in summary["paired"]}
    assert paired[("mbpo-baseline", "drqv2", 10_000)]["mean"] == pytest.approx(0.3)
    assert paired[("mbpo-baseline", "drqv2", 20_000)]["mean"] == pytest.approx((0.1 + 0.0 + 0.8) / 3)
    assert (tmp_path / "curves.png").is_file()


def _config(*extra: str) -> dict:
    from coco_rl.rl.config import parse_overrides

    return parse_overrides(["preset=debug", f"task={TASK}", "algo=drqv2", "seed=0", "total_frames=20000",
                            *extra]).to_dict()


def _cell(root: Path, config: dict, frames: int = 20_000) -> Path:
    path = bench.run_dir(root, TASK, "drqv2", 0) / "metrics.json"
    path.parent.mkdir(parents=True)
    history = [{"frames": 10_000, "success_rate": 0.25}, {"frames": frames, "success_rate": 0.75}]
    path.write_text(json.dumps({"frames": frames, "history": history, "config": config}))
    return path


ARGS = ["--tasks", TASK, "--methods", "drqv2", "--seeds", "0", "--preset", "debug", "--frames", "20000",
        "--at", "20000", "--quiet"]


def test_results_record_makes_a_run_done_and_feeds_the_report(tmp_path, monkeypatch):
    """A run recorded under --results is not run again and the report reads it; a run that
    finishes under --out is copied into --results."""
    out, results = tmp_path / "out", tmp_path / "results"
    _cell(results, _config())
    monkeypatch.setattr(bench.subprocess, "run", lambda *a, **k: pytest.fail("a recorded run was started"))
    summary = bench.main([*ARGS, "--out", str(out), "--results", str(results)])
    assert summary["table"][0]["mean"] == 0.75

    def finish(cmd, env):  # the recipe, as far as the benchmark sees it: a metrics.json under out=
        folder = Path(next(c for c in cmd if c.startswith("out=")).removeprefix("out="))
        _cell(folder.parents[2], _config("seed=1"))
        return bench.subprocess.CompletedProcess(cmd, 0)

    (results / TASK / "drqv2" / "seed0" / "metrics.json").unlink()
    monkeypatch.setattr(bench.subprocess, "run", finish)
    bench.main([*ARGS, "--out", str(out), "--results", str(results)])
    copied = json.loads((results / TASK / "drqv2" / "seed0" / "metrics.json").read_text())
    assert copied["history"][-1]["success_rate"] == 0.75 and copied["config"]["seed"] == 1


def test_results_record_of_other_options_stops_naming_them(tmp_path, monkeypatch):
    results = tmp_path / "results"
    _cell(results, _config("demos=5"))
    monkeypatch.setattr(bench.subprocess, "run", lambda *a, **k: pytest.fail("a run was started"))
    with pytest.raises(SystemExit, match=r"other options \(demos=5 there, 0 here\)"):
        bench.main([*ARGS, "--out", str(tmp_path / "out"), "--results", str(results)])


def test_later_results_folders_lend_the_same_runs_and_pass_over_others(tmp_path, monkeypatch):
    """A cell recorded in a later --results folder with the options asked for is done; one of
    other options there is another study's and is run (and recorded in the first folder)."""
    out, mine, other = tmp_path / "out", tmp_path / "mine", tmp_path / "other"
    # DrQ-v2 reads no world-model option: a world-model --set leaves its recorded run the same run
    _cell(other, _config())
    monkeypatch.setattr(bench.subprocess, "run", lambda *a, **k: pytest.fail("a recorded run was started"))
    args = [*ARGS, "--out", str(out), "--set", "mbpo.model.transformer.copy_logit=6", "--results", str(mine), str(other)]
    summary = bench.main(args)
    assert summary["table"][0]["mean"] == 0.75
    assert not (mine / TASK).exists()

    started = []

    def finish(cmd, env):
        started.append(cmd)
        folder = Path(next(c for c in cmd if c.startswith("out=")).removeprefix("out="))
        _cell(folder.parents[2], _config())
        return bench.subprocess.CompletedProcess(cmd, 0)

    (other / TASK / "drqv2" / "seed0" / "metrics.json").write_text(
        json.dumps({"frames": 20_000, "history": [{"frames": 20_000, "success_rate": 0.1}], "config": _config("demos=5")}))
    monkeypatch.setattr(bench.subprocess, "run", finish)
    bench.main([*ARGS, "--out", str(out), "--results", str(mine), str(other)])
    assert len(started) == 1 and (mine / TASK / "drqv2" / "seed0" / "metrics.json").is_file()


def test_report_reads_the_first_results_folder_as_recorded(tmp_path):
    """--report draws no runs, so it reads the study's own record whatever --set it is given
    (docs/rl.md's report commands pass none); only lent cells must be the same run."""
    results = tmp_path / "results"
    _cell(results, _config("demos=5"))
    summary = bench.main([*ARGS, "--report", "--out", str(tmp_path / "out"), "--results", str(results)])
    assert summary["table"][0]["mean"] == 0.75
    summary = bench.main([*ARGS, "--report", "--out", str(tmp_path / "out2"), "--results", str(tmp_path / "none"),
                          str(results)])
    assert summary["table"] == []


def test_versus_pairs_each_method_with_its_cells_in_another_study(tmp_path):
    """--versus: the other study's cells join the table as '<method> @ <name>' and each method is
    paired with them seed by seed; expected values by hand."""
    new, old = tmp_path / "new", tmp_path / "old"
    for seed, (a, b) in enumerate([((0.5, 0.9), (0.0, 0.3)), ((0.4, 0.7), (0.1, 0.7)), ((0.6, 1.0), (0.0, 0.2))]):
        _run(new, "drqv2", seed, list(a))
        _run(old, "drqv2", seed, list(b))
    summary = bench.main(["--report", "--out", str(tmp_path / "out"), "--tasks", TASK, "--methods", "drqv2",
                          "--at", "10000", "20000", "--results", str(new), "--versus", str(old)])
    rows = {(r["method"], r["frames"]): r["mean"] for r in summary["table"]}
    assert rows[("drqv2 @ old", 20_000)] == pytest.approx(1.2 / 3)
    assert rows[("drqv2", 10_000)] == pytest.approx(0.5)
    paired = {(r["a"], r["b"], r["frames"]): r for r in summary["paired"]}
    assert set(paired) == {("drqv2", "drqv2 @ old", 10_000), ("drqv2", "drqv2 @ old", 20_000)}
    # differences 0.6, 0.0, 0.8 at 20k: mean 0.467, sd 0.416, t(2) = 4.303
    r = paired[("drqv2", "drqv2 @ old", 20_000)]
    assert r["mean"] == pytest.approx(1.4 / 3)
    assert r["high"] - r["mean"] == pytest.approx(4.3027 * 0.41633 / 3 ** 0.5, abs=2e-3)
    assert "drqv2 - drqv2 @ old" in (tmp_path / "out" / "summary.md").read_text()
    with pytest.raises(SystemExit, match="--versus .*no such folder"):
        bench.main(["--report", "--out", str(tmp_path / "out"), "--versus", str(tmp_path / "missing")])


def test_mean_from_averages_each_run_over_its_later_evaluations(tmp_path):
    """--mean-from: each run's mean over its evaluations from that frame count on, in the table and
    paired; a run that did not reach --frames has none. Expected values by hand."""
    new, old = tmp_path / "new", tmp_path / "old"
    for seed, (a, b) in enumerate([((0.0, 0.5, 0.9), (0.0, 0.0, 0.3)), ((0.0, 0.4, 0.7), (0.0, 0.1, 0.7)),
                                   ((0.0, 0.6, 1.0), (0.0, 0.0, 0.2))]):
        _run(new, "drqv2", seed, list(a))
        _run(old, "drqv2", seed, list(b))
    _run(new, "drqv2", 3, [0.0, 1.0])  # stopped at 20k of 30k: no mean, no pair
    summary = bench.main(["--report", "--out", str(tmp_path / "out"), "--tasks", TASK, "--methods", "drqv2",
                          "--seeds", "0", "1", "2", "3", "--at", "30000", "--frames", "30000", "--mean-from", "20000",
                          "--results", str(new), "--versus", str(old)])
    column = "mean 20,000-30,000"
    rows = {(r["method"], r["frames"]): r for r in summary["table"]}
    assert rows[("drqv2", column)]["per_seed"] == pytest.approx({0: 0.7, 1: 0.55, 2: 0.8})
    assert rows[("drqv2 @ old", column)]["mean"] == pytest.approx((0.15 + 0.4 + 0.1) / 3)
    paired = {(r["a"], r["b"], r["frames"]): r for r in summary["paired"]}
    assert paired[("drqv2", "drqv2 @ old", column)]["mean"] == pytest.approx((0.55 + 0.15 + 0.7) / 3)
    assert "success, mean 20,000-30,000 frames" in (tmp_path / "out" / "summary.md").read_text()
    with pytest.raises(SystemExit, match="--mean-from 40000: must lie in"):
        bench.main(["--report", "--out", str(tmp_path / "out"), "--mean-from", "40000"])

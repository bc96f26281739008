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


def test_update_cost_benchmark_runs_and_names_its_settings(capsys):
    spec = importlib.util.spec_from_file_location("mbpo_cost", ROOT / "benchmarks" / "mbpo_update_cost.py")
    cost = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cost)
    cost.main(["--clip-horizons", "0", "2", "--repeats", "1", "--updates", "1"])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in lines[1:]}
    assert rows == {"0 (= horizon 10)": "11", "2": "3"}  # clip frames: context 1 + clip transitions

"""benchmarks/mbpo_update_cost.py: the settings it names (the MBPO study itself: tests/test_study.py)."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_update_cost_benchmark_runs_and_names_its_settings(capsys):
    spec = importlib.util.spec_from_file_location("mbpo_cost", ROOT / "benchmarks" / "mbpo_update_cost.py")
    cost = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cost)
    cost.main(["--clip-horizons", "0", "2", "--repeats", "1", "--updates", "1"])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in lines[1:]}
    assert rows == {"0 (= horizon 10)": "11", "2": "3"}  # clip frames: context 1 + clip transitions

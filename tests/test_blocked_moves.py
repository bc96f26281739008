"""benchmarks/blocked_moves.py: the nearest-branch score by hand and the split by blockage."""

import importlib.util
from pathlib import Path

import torch

from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("blocked_moves", ROOT / "benchmarks" / "blocked_moves.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def test_nearest_branch_by_hand():
    branches = torch.zeros(2, 3, 3, 2, 2)
    branches[:, 1] = 10.0
    branches[:, 2] = 20.0
    pred = torch.stack([torch.full((3, 2, 2), 9.0), torch.full((3, 2, 2), 16.0)])
    right, mse = bench.nearest_branch(pred, branches, 1)
    # state 0: distances 81, 1, 121 -> branch 1; state 1: 256, 36, 16 -> branch 2
    assert right.tolist() == [True, False]
    assert mse.tolist() == [1.0, 36.0]


def test_measure_splits_every_action_by_the_blocked_flag(tmp_path, ssmb_test):
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)), tmp_path / "ck")
    rows = bench.measure(str(ckpt), ssmb_test)
    n_blocked = int(ssmb_test.data["blocked"][:].sum())
    assert [(r["action"], r["states"]) for r in rows] == [(a, s) for a in ("left", "right", "forward") for s in ("blocked", "free")]
    assert [r["n"] for r in rows] == [n_blocked, len(ssmb_test) - n_blocked] * 3
    assert all(0.0 <= r["right"] <= 1.0 and r["mse"] >= 0.0 for r in rows)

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
    rows = bench.measure(str(ckpt), ssmb_test, failures=str(tmp_path / "fail"))
    blocked = ssmb_test.data["blocked"][:]
    n_blocked = int(blocked.sum())
    # what blocks the cell ahead, from the states by hand: (x, y) + the direction's step
    walls = obstacles = 0
    for pos, d, layout, b in zip(ssmb_test.data["state", "agent_pos"][:], ssmb_test.data["state", "agent_dir"][:],
                                 ssmb_test.data["state", "layout"][:], blocked):
        x, y = int(pos[0]) + (1, 0, -1, 0)[int(d)], int(pos[1]) + (0, 1, 0, -1)[int(d)]
        walls += bool(b) and int(layout[y, x]) == 1
        obstacles += bool(b) and int(layout[y, x]) == 3
    assert walls + obstacles == n_blocked
    groups = ("blocked", "free", "blocked: wall", "blocked: obstacle")
    assert [(r["action"], r["states"]) for r in rows] == [(a, s) for a in ("left", "right", "forward") for s in groups]
    assert [r["n"] for r in rows] == [n_blocked, len(ssmb_test) - n_blocked, walls, obstacles] * 3
    assert all(0.0 <= r["right"] <= 1.0 and r["mse"] >= 0.0 and 0.0 <= r["agent_kept"] <= 1.0 for r in rows if r["n"])
    forward = [r for r in rows if r["action"] == "forward" and r["states"] in ("blocked", "free")]
    # an untrained model cannot draw the agent's next cells: its failures are drawn
    assert all(r["agent_kept"] < 1.0 for r in forward)
    assert len(list((tmp_path / "fail").glob("*_forward_failures.png"))) == 1


def test_tiles_match_by_hand():
    true = torch.zeros(1, 3, 64, 64, dtype=torch.uint8)
    true[0, :, 8:16, 8:16] = 200  # the agent in cell (1, 1)
    cells = [torch.tensor([[1, 1]]), torch.tensor([[2, 1]])]
    same = true.clone()
    gone = true.clone()
    gone[0, :, 8:16, 8:16] = 0  # the agent lost
    noisy = true.clone()
    noisy[0, 0, 8, 8:11] = 0  # 3 of the 192 values (8 x 8 x 3) in the cell off: under 5%
    elsewhere = true.clone()
    elsewhere[0, :, 40:48, 40:48] = 255  # a change outside the listed cells
    got = [bool(bench.tiles_match(p, true, cells)) for p in (same, gone, noisy, elsewhere)]
    assert got == [True, False, True, True]
    assert bool(bench.tiles_match(gone, true, [torch.tensor([[2, 1]])]))  # only the listed cells count

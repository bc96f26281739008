"""The held-out splits of the main job: curves score ``val``, the final evaluation ``test``,
and a dataset without the split a phase needs is an error (never an evaluation on ``train``)."""

import pytest
import torch

from coco_rl.data.storage import DatasetError
from coco_rl.data.trajectories import make_trajectory, write_trajectories
from coco_rl.evaluation import branch
from coco_rl.training import parse_overrides, run


def _trajectories(n, seed):
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (n, 7, 3, 64, 64), generator=g, dtype=torch.uint8)
    return [make_trajectory(f, torch.rand(6, 4, generator=g) * 2 - 1) for f in frames]


def _args(tmp_path, data, *extra):
    return ["preset=debug", f"data.name={data}", f"out={tmp_path / 'out'}", "progress=false", "tokenizer.steps=2",
            "steps=4", *extra]


def test_curves_score_val_and_the_final_evaluation_scores_test(ssmb_root, tmp_path, monkeypatch):
    calls = []
    real = branch.evaluate

    def spy(model, dataset, indices=None, **kw):
        calls.append((dataset.split, len(indices)))
        return real(model, dataset, indices, **kw)

    monkeypatch.setattr(branch, "evaluate", spy)
    res = run(parse_overrides(_args(tmp_path, ssmb_root, "eval.every=2", "eval.states=10", "eval.final_states=12")))
    # steps 0 and 2 on val, the final evaluation on test, then the curve's last point (step 4) on val
    assert calls == [("val", 10), ("val", 10), ("test", 12), ("val", 10)]
    assert [h["step"] for h in res["history"]] == [0, 2, 4]
    assert res["evaluated_on"] == "Mini-SSMB test split"


def test_a_dataset_without_the_held_out_split_is_an_error(tmp_path):
    no_val = write_trajectories(tmp_path / "no_val", {"train": _trajectories(2, 0), "test": _trajectories(1, 1)},
                                source="toy", algebra="metaworld")
    with pytest.raises(DatasetError, match=r"no 'val' split .*needed by the curves \(eval.every=2; 0 turns them off\)"):
        run(parse_overrides(_args(tmp_path, no_val, "eval.every=2")))
    res = run(parse_overrides(_args(tmp_path, no_val, "eval.every=0", "steps=1")))  # no curves: test alone suffices
    assert res["history"] == [] and res["final"]["n_clips"] == 6  # the test episode's 6 one-step windows, not train's 12
    train_only = write_trajectories(tmp_path / "train_only", {"train": _trajectories(2, 0)}, source="toy",
                                    algebra="metaworld")
    with pytest.raises(DatasetError, match=r"no 'test' split \(it has \['train'\]\)"):  # not evaluated on train
        run(parse_overrides(_args(tmp_path, train_only, "eval.every=0")))


def test_planning_episodes_come_from_the_split_asked_for():
    from coco_rl.data.mini_ssmb import MiniSSMBConfig
    from coco_rl.planning.minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask

    test = MiniGridGoalTask(MiniGridGoalConfig(episodes=3, train_seeds=50))
    val = MiniGridGoalTask(MiniGridGoalConfig(episodes=3, train_seeds=50, split="val"))
    test_seeds = [ep.layout_seed for ep in test]
    val_seeds = [ep.layout_seed for ep in val]
    assert all(s % 2 == 1 and s < 10**12 for s in test_seeds)  # odd: Mini-SSMB test seeds
    # val rooms: Mini-SSMB val seeds (from 10**12), never a training room
    cfg = MiniSSMBConfig()
    assert all(10**12 <= s < 10**12 + 10**6 for s in val_seeds)
    assert all(s == cfg.episode_seed("val", s - 10**12) for s in val_seeds)
    with pytest.raises(ValueError, match="split must be 'test' or 'val'"):
        MiniGridGoalTask(MiniGridGoalConfig(episodes=1, train_seeds=50, split="train"))

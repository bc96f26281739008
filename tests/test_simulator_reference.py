"""The simulator branches of a MetaWorld collection (needs the ``metaworld`` extra and an
offscreen OpenGL backend, like tests/test_metaworld.py)."""

import os

import pytest

pytest.importorskip("metaworld")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from coco_rl.data.metaworld import collect_metaworld  # noqa: E402
from coco_rl.data.storage import DatasetError  # noqa: E402
from coco_rl.data.trajectories import TrajectoryDataset, make_trajectory, write_trajectories  # noqa: E402
from coco_rl.envs.metaworld import MetaWorldPixelEnv  # noqa: E402
from coco_rl.evaluation.simulator_reference import (  # noqa: E402
    branch_form, branch_scores, load_branches, save_branches, simulator_branches, simulator_reference)
from coco_rl.models import CoCoWorldModel, WorldModelConfig  # noqa: E402

TASK = "button-press-topdown-wall"


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    root = collect_metaworld(tmp_path_factory.mktemp("mw") / "mw", tasks=[TASK], episodes_per_task=1,
                             test_episodes_per_task=1, max_steps=6, image_size=64, noise=0.3, explore=0.5,
                             seed=0, action_repeat=2, progress=False)
    return TrajectoryDataset(root, "test")


@pytest.fixture(scope="module")
def branches(collection):
    return simulator_branches(collection, horizon=2, progress=False)


def test_replay_reproduces_the_recording(collection, branches):
    td, check = branches
    assert check["replay_max_abs_diff"] == 0 and check["replay_frames_differing"] == 0
    assert td["clip"].tolist() == [[0, 1], [2, 3], [4, 5]]  # non-overlapping windows of K = 2
    # the factual branch is the recorded future, frame for frame
    assert torch.equal(td["branches"][:, 0], td["truth"])
    assert torch.equal(td["truth"][1], collection.data["next", "pixels"][2:4])
    assert torch.equal(td["current"], collection.data["pixels"][[0, 2, 4]])
    sim = simulator_reference(td)
    assert sim["ARC_ref"] == pytest.approx(1.0) and sim["n_clips"] == 3 and len(sim["ARC_inv_k"]) == 2


def test_branches_match_a_fresh_replay(collection, branches):
    """Independent of the state snapshots: reset, step the recorded actions up to s_t with
    the env's own step, then the branch's actions."""
    td, _ = branches
    seed = collection.metadata["info"]["episode_seeds"]["test"][TASK][0]
    actions = collection.data["action"]
    env = MetaWorldPixelEnv(TASK, image_size=64, max_steps=6, action_repeat=2)
    try:
        for j, name in ((1, "inverse"), (2, "zero")):
            env.set_seed(seed)
            env.reset()
            for t in range(2):  # to s_2, the second clip's start
                env.step(TensorDict({"action": actions[t]}, []))
            branch_actions = td["actions"][1, j]
            expected = actions[2:4].clone()
            expected[:, :3] = -expected[:, :3] if name == "inverse" else 0.0  # the gripper is kept
            assert torch.equal(branch_actions, expected)
            frames = [env.step(TensorDict({"action": a}, []))["next", "pixels"] for a in branch_actions]
            assert torch.equal(torch.stack(frames), td["branches"][1, j]), name
    finally:
        env.close()


def test_branches_of_one_task(tmp_path):
    """Two tasks of 6 test steps each, in task order: reach's clips of K = 2 are storage
    steps 6..11, with the branches the unfiltered run gives them."""
    root = collect_metaworld(tmp_path / "two", tasks=[TASK, "reach"], episodes_per_task=1, test_episodes_per_task=1,
                             max_steps=6, image_size=64, noise=0.3, explore=0.5, seed=0, action_repeat=2,
                             progress=False)
    td, check = simulator_branches(root, horizon=2, tasks=["reach"], progress=False)
    assert td["clip"].tolist() == [[6, 7], [8, 9], [10, 11]] and check["tasks"] == ["reach"]
    assert check["replay_max_abs_diff"] == 0
    every = simulator_branches(root, horizon=2, progress=False)[0]  # both tasks: 6 clips
    assert every["clip"].tolist()[3:] == td["clip"].tolist()
    for key in ("current", "truth", "actions", "branches"):
        assert torch.equal(every[key][3:], td[key]), key
    with pytest.raises(ValueError, match=r"tasks \['hammer'\] are not in"):
        simulator_branches(root, horizon=2, tasks=["hammer"], progress=False)


def test_branch_form_by_hand():
    g = torch.Generator().manual_seed(0)
    true = torch.randint(0, 256, (4, 3, 2, 3, 8, 8), dtype=torch.uint8, generator=g)
    perfect = branch_form(true, true)
    assert perfect["ARC_branch"] == 1.0 and perfect["ARC_branch_k"] == [1.0, 1.0]
    # a model that predicts the factual future whatever the action: right on the factual branch only
    blind = branch_form(true[:, :1].expand(-1, 3, -1, -1, -1, -1), true)
    assert (blind["ARC_ref"], blind["ARC_inv"], blind["ARC_zero"]) == (1.0, 0.0, 0.0)
    assert blind["ARC_branch"] == pytest.approx(1 / 3)


def test_save_load_roundtrip_and_bad_files(tmp_path, branches):
    td, check = branches
    path = save_branches(td, check, tmp_path / "b.safetensors")
    again, check2 = load_branches(path)
    assert check2 == check and all(torch.equal(again[k], td[k]) for k in td.keys())
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(DatasetError, match="not a readable safetensors file"):
        load_branches(tmp_path / "bad.safetensors")
    with pytest.raises(FileNotFoundError, match="no simulator branches file"):
        load_branches(tmp_path / "missing.safetensors")


def test_not_a_metaworld_collection(tmp_path):
    traj = make_trajectory(torch.zeros(5, 3, 8, 8, dtype=torch.uint8), torch.zeros(4, 4))
    root = write_trajectories(tmp_path / "toy", {"test": [traj]}, source="toy")
    with pytest.raises(DatasetError, match="not a MetaWorld collection with recorded episode seeds"):
        simulator_branches(root, horizon=2, progress=False)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        simulator_branches(root, horizon=0, progress=False)


def test_branch_scores_of_a_model(collection, branches):
    td, _ = branches
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2,
                                                   context_frames=2)).eval()
    scores = branch_scores(model, td, collection, progress=False)
    assert scores["n_clips"] == 3 and len(scores["ARC_branch_k"]) == 2
    for key in ("ARC_branch", "ARC_ref", "ARC_inv", "ARC_zero", "ceiling_ARC_branch"):
        assert 0.0 <= scores[key] <= 1.0, key


def _eval(*options):
    from coco_rl.evaluation.recipe import evaluate_checkpoint, parse_eval_args

    return evaluate_checkpoint(parse_eval_args(["progress=false", *options]))


def test_eval_recipe_scores_against_the_simulator_branches(tmp_path, collection, branches, capsys):
    """``simulator_branches=true``: the model's branch scores on the simulator's branches of
    the collection (those of the fixture, computed here independently), the simulator's own
    scores beside them, the branches cached and read back."""
    from coco_rl.models import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2)),
                           tmp_path / "ckpt")
    options = [f"checkpoint={ckpt}", f"data={collection.root}", "horizon=2", "simulator_branches=true",
               f"out={tmp_path / 'o'}"]
    result = _eval(*options)
    m = result["metrics"]
    td, _ = branches
    expected = branch_scores(load_checkpoint(ckpt).eval(), td, collection, progress=False)
    assert m["form"] == "simulator_branches" and result["columns"][0] == "ARC_branch"
    for key in ("ARC_branch", "ARC_ref", "ARC_inv", "ARC_zero", "ceiling_ARC_branch", "n_clips"):
        assert m[key] == pytest.approx(expected[key]), key
    assert m["simulator"]["delta"]["ARC_ref"] == pytest.approx(1.0) and m["simulator"]["branch"]["ARC_branch"] == 1.0
    assert m["replay_max_abs_diff"] == 0 and (tmp_path / "o" / "rollouts.png").is_file()
    cache = tmp_path / "o" / "branches_2_all.safetensors"
    assert m["branches_file"] == str(cache)
    stamp = cache.stat().st_mtime_ns
    again = _eval(*options, "readout=mean")  # the branches are read back, not replayed
    assert cache.stat().st_mtime_ns == stamp and again["metrics"]["readout"] == "mean"
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("eval_recipe", Path(__file__).parents[1] / "recipes" / "eval_worldmodel.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    recipe.main([*options, "progress=false"])
    printed = capsys.readouterr().out
    assert "simulator_branches form" in printed and "true simulator: delta ARC_ref 1.0000" in printed
    assert f"{m['ARC_branch']:.4f}" in printed.splitlines()[-2]  # the table's row, above the file line
    with pytest.raises(ValueError, match="holds the branches of other clips \\(horizon 2 there, 1 here\\)"):
        _eval(*options, "horizon=1", f"branches_cache={cache}")
    with pytest.raises(ValueError, match=r"tasks \['hammer'\] are not in"):
        _eval(*options, "tasks=hammer")

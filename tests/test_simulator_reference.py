"""The simulator branches of a MetaWorld collection (needs the ``metaworld`` extra and an
offscreen OpenGL backend, like tests/test_metaworld.py)."""

import json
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


def _bench(name):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_metaworld_branches_benchmark(tmp_path, collection):
    from coco_rl.models import save_checkpoint

    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2)),
                           tmp_path / "ckpt")
    bench = _bench("metaworld_branches")
    args = ["--data", str(collection.root), "--horizon", "2", "--max-clips", "0", "--out", str(tmp_path / "o"),
            "--quiet", "--checkpoints", f"m={ckpt}"]
    scores = bench.main(args)
    cache = tmp_path / "o" / "branches_2_all.safetensors"
    assert cache.is_file() and (tmp_path / "o" / "table.md").is_file()
    assert scores["simulator"]["delta"]["ARC_ref"] == pytest.approx(1.0)
    assert 0.0 <= scores[f"m={ckpt}"]["branch"]["ARC_branch"] <= 1.0
    stamp = cache.stat().st_mtime_ns
    bench.main(args)  # the branches are read back, not recomputed
    assert cache.stat().st_mtime_ns == stamp
    # unchanged checkpoint: its scores are reused; retrained in place: scored again
    first = scores[f"m={ckpt}"]
    scores_file = tmp_path / "o" / "scores.json"
    saved = json.loads(scores_file.read_text())
    saved[f"m={ckpt}"]["branch"]["ARC_branch"] = -1.0  # a marker only a reuse would return
    scores_file.write_text(json.dumps(saved))
    assert bench.main(args)[f"m={ckpt}"]["branch"]["ARC_branch"] == -1.0
    torch.manual_seed(1)
    save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2)), ckpt)
    again = bench.main(args)[f"m={ckpt}"]
    assert again["branch"]["ARC_branch"] != -1.0 and again["sha256"] != first["sha256"]
    # the rounded-mean readout is scored as a row of its own beside the argmax one
    both = bench.main(["--readout", "mean"] + args)
    assert f"m={ckpt}" in both and 0.0 <= both[f"m, readout=mean={ckpt}"]["branch"]["ARC_branch"] <= 1.0
    assert "| m, readout=mean (" in (tmp_path / "o" / "table.md").read_text()
    with pytest.raises(SystemExit, match="LABEL=DIR"):
        bench.main(args[:-1] + ["no-label"])


def test_metaworld_branches_compare_pairs_rows_by_seed():
    """Differences 0.2 and 0.1: mean 0.15, sd sqrt(0.005), half-width t_0.975(1) = 12.706 times
    sd / sqrt(2) = 0.635."""
    bench = _bench("metaworld_branches")

    def row(label, arc):
        return {"label": label, "path": "p", "branch": {k: arc for k in bench.BRANCH_KEYS}}

    scores = {"simulator": {}, "c0=p": row("c0", 0.5), "c1=p": row("c1", 0.4),
              "b0=p": row("b0", 0.3), "b1=p": row("b1", 0.3)}
    r = bench.compare(scores, "coco=c0,c1", "baseline=b0,b1")["differences"]["ARC_branch"]
    assert r["mean"] == pytest.approx(0.15) and r["high"] - r["mean"] == pytest.approx(0.6353, abs=1e-3)
    assert not r["significant"]
    # --readout mean pairs the same labels' mean-readout rows: differences 0.1 and 0.1
    scores.update({"cm0=p": row("c0, readout=mean", 0.6), "cm1=p": row("c1, readout=mean", 0.5),
                   "bm0=p": row("b0, readout=mean", 0.5), "bm1=p": row("b1, readout=mean", 0.4)})
    m = bench.compare(scores, "coco=c0,c1", "baseline=b0,b1", readout="mean")["differences"]["ARC_branch"]
    assert m["mean"] == pytest.approx(0.1) and m["sd"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(SystemExit, match="no scored row labelled"):
        bench.compare(scores, "coco=c0,c9", "baseline=b0,b1")
    with pytest.raises(SystemExit, match="pairs by seed"):
        bench.compare(scores, "coco=c0,c1", "baseline=b0")


def test_lag_fit_recovers_known_weights(tmp_path):
    """Hand moves built as 2 a_t + 5 a_{t-1} (metres): the fit gives 2,000 and 5,000 mm per unit."""
    g = torch.Generator().manual_seed(0)
    trajs = []
    for _ in range(3):
        a = torch.rand(12, 4, generator=g) * 2 - 1
        move = 2 * a[:, :3] + 5 * torch.cat([torch.zeros(1, 3), a[:-1, :3]])
        pos = torch.cat([torch.zeros(1, 3), move.cumsum(0)])
        state = torch.zeros(13, 39)
        state[:, :3] = pos
        trajs.append(make_trajectory(torch.zeros(13, 3, 8, 8, dtype=torch.uint8), a,
                                     extra={"state": state[:-1], "next.state": state[1:]}))
    root = write_trajectories(tmp_path / "lag", {"train": trajs}, source="metaworld")
    w = _bench("metaworld_lag").fit(str(root))
    assert w[0] == pytest.approx([2000.0] * 3, abs=1e-3) and w[1] == pytest.approx([5000.0] * 3, abs=1e-3)
    assert w[2] == pytest.approx([0.0] * 3, abs=1e-3)

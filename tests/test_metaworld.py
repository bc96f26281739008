"""MetaWorld pixel env, scripted experts and data collection (needs the ``metaworld`` extra
and a working offscreen OpenGL backend: ``MUJOCO_GL=egl`` by default)."""

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from coco_rl.data import TrajectoryDataset  # noqa: E402
from coco_rl.data.metaworld import PAPER_TASKS, collect_metaworld, episode_seed  # noqa: E402
from coco_rl.envs import MetaWorldExpertPolicy, MetaWorldPixelEnv  # noqa: E402

TASK = "button-press-topdown-wall"

try:
    _probe = MetaWorldPixelEnv(TASK, seed=0, max_steps=2)
    _probe.reset()
    _probe.close()
except RuntimeError as e:  # no usable OpenGL backend on this machine
    pytest.skip(f"MuJoCo offscreen rendering unavailable: {e}", allow_module_level=True)


@pytest.fixture(scope="module")
def env():
    e = MetaWorldPixelEnv(TASK, seed=0, max_steps=5)
    yield e
    e.close()


def test_check_env_specs(env):
    check_env_specs(env, seed=0)


def test_check_env_specs_frame_stack():
    e = MetaWorldPixelEnv("reach", seed=0, max_steps=3, frame_stack=2, image_size=32, state=False)
    try:
        check_env_specs(e, seed=0)
        td = e.rollout(3)
        assert td["pixels"].shape == (3, 2, 3, 32, 32)
        assert "state" not in td.keys()
        # the reset frame is repeated, then the window slides
        assert torch.equal(td["pixels"][0, 0], td["pixels"][0, 1])
        assert torch.equal(td["next", "pixels"][0, 0], td["pixels"][0, 1])
    finally:
        e.close()


def test_output_keys_shapes(env):
    td = env.reset()
    assert td["pixels"].shape == (3, 64, 64) and td["pixels"].dtype == torch.uint8
    assert td["state"].shape == (39,) and td["state"].dtype == torch.float32
    assert td["success"].shape == (1,) and td["success"].dtype == torch.bool
    assert env.action_spec.shape == (4,)
    assert float(env.action_spec.space.low.min()) == -1.0 and float(env.action_spec.space.high.max()) == 1.0
    td = env.rand_step(td)
    for key in ("pixels", "state", "reward", "done", "terminated", "truncated", "success"):
        assert ("next", key) in td.keys(include_nested=True)
    assert td["next", "success"].dtype == torch.bool and td["next", "reward"].shape == (1,)
    assert td["pixels"].float().std() > 10  # a real image, not a blank buffer
    # the goal is observable (MT1 setting): the last 3 state entries are not zeroed
    assert td["next", "state"][-3:].abs().sum() > 0


def test_upright_is_metaworld_render_flipped(env):
    """Ours is MuJoCo's (and MetaWorld's own ``render()``) frame with the rows reversed."""
    import mujoco
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env.reset()
    env.rand_step()
    raw = env.render_raw()
    ours = env.render()
    assert np.array_equal(ours, raw[::-1])
    assert torch.equal(env._frames[-1], torch.from_numpy(raw[::-1].copy()).permute(2, 0, 1))

    # MetaWorld's own renderer (gymnasium's) at the same state and render settings
    ref = ALL_V3_ENVIRONMENTS[f"{TASK}-v3"](render_mode="rgb_array", camera_name="corner", width=64, height=64)
    src = env._mw
    m = ref.model
    m.vis.global_.offwidth = m.vis.global_.offheight = 64
    m.vis.quality.shadowsize, m.vis.quality.offsamples = 0, 0
    m.body_pos[:], m.site_pos[:] = src.model.body_pos, src.model.site_pos
    ref.data.qpos[:], ref.data.qvel[:] = src.data.qpos, src.data.qvel
    ref.data.mocap_pos[:], ref.data.mocap_quat[:] = src.data.mocap_pos, src.data.mocap_quat
    mujoco.mj_forward(m, ref.data)
    ref.data.site_xpos[:] = src.data.site_xpos
    viewer = ref.mujoco_renderer._get_viewer("rgb_array")
    viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    theirs = ref.render()
    viewer.make_context_current()
    viewer.con.free()  # in its own GL context (gymnasium leaves it to the garbage collector)
    ref.close()
    assert np.abs(theirs.astype(int) - raw.astype(int)).mean() < 1.0
    assert np.abs(theirs[::-1].astype(int) - ours.astype(int)).mean() < 1.0


def test_flip_options():
    e = MetaWorldPixelEnv(TASK, seed=0, max_steps=2, flip="rotate180", image_size=32)
    try:
        e.reset()
        assert np.array_equal(e.render(), e.render_raw()[::-1, ::-1])
    finally:
        e.close()
    with pytest.raises(ValueError, match="flip"):
        MetaWorldPixelEnv(TASK, flip="sideways")
    with pytest.raises(ValueError, match="camera"):
        MetaWorldPixelEnv(TASK, camera="nope")
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        MetaWorldPixelEnv("no-such-task")


def test_action_out_of_range_raises(env):
    td = env.reset()
    td["action"] = torch.tensor([0.0, 1.5, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        env.step(td)
    td["action"] = torch.tensor([0.0, float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)
    td["action"] = torch.tensor([1.0, -1.0, 0.0, 1.0])  # the bounds themselves are fine
    env.step(td)


def test_truncation_at_max_steps(env):
    td = env.rollout(20)
    assert td.batch_size == (5,)
    assert td["next", "truncated"].squeeze(-1).tolist() == [False] * 4 + [True]
    assert td["next", "done"].squeeze(-1).tolist() == [False] * 4 + [True]
    assert not td["next", "terminated"].any()


def test_seeded_reset_reproducible(env):
    env.set_seed(7)
    a = env.reset()
    b = env.reset()  # the next draw: another start
    env.set_seed(7)
    c = env.reset()
    assert torch.equal(a["pixels"], c["pixels"]) and torch.equal(a["state"], c["state"])
    assert not torch.equal(a["state"], b["state"])
    other = MetaWorldPixelEnv(TASK, seed=7, max_steps=5)
    try:
        d = other.reset()
        assert torch.equal(a["pixels"], d["pixels"]) and torch.equal(a["state"], d["state"])
    finally:
        other.close()


def test_expert_succeeds_without_noise():
    e = MetaWorldPixelEnv(TASK, seed=1, max_steps=100, image_size=16)
    try:
        td = e.rollout(100, MetaWorldExpertPolicy(TASK, noise=0.0))
        assert td.batch_size == (100,)
        assert td["next", "success"].any()
        assert td["action"].abs().max() <= 1.0
    finally:
        e.close()


def test_expert_noise_clipped_and_seeded():
    pol = MetaWorldExpertPolicy(TASK, noise=0.5, seed=3)
    e = MetaWorldPixelEnv(TASK, seed=0, max_steps=5, image_size=16)
    try:
        td = e.reset()
        a1 = pol(td.clone())["action"]
        pol.reseed(3)
        a2 = pol(td.clone())["action"]
        assert torch.equal(a1, a2) and a1.abs().max() <= 1.0
        clean = MetaWorldExpertPolicy(TASK)(td.clone())["action"]
        assert not torch.equal(a1, clean)
    finally:
        e.close()


def test_expert_explore_mixes_uniform_actions():
    state = MetaWorldPixelEnv(TASK, seed=0, max_steps=2, image_size=16)
    try:
        s = state.reset()["state"].numpy()
    finally:
        state.close()
    expert = MetaWorldExpertPolicy(TASK).act(s)
    pol = MetaWorldExpertPolicy(TASK, noise=0.0, seed=0, explore=0.5)
    acts = np.stack([pol.act(s) for _ in range(400)])
    own = np.all(acts == expert, axis=1)
    # Binomial(400, 0.5): 0.5 +- 0.1 is over 4 standard deviations
    assert 0.4 < own.mean() < 0.6
    explored = acts[~own]
    assert np.abs(explored).max() <= 1.0 and np.abs(explored.mean(0)).max() < 0.15
    # uniform on [-1, 1]: variance 1/3
    assert np.allclose(explored.var(0), 1 / 3, atol=0.08)
    # explore=0 draws nothing extra: the noise stream of an expert-only policy
    a = MetaWorldExpertPolicy(TASK, noise=0.3, seed=5, explore=0.0)
    b = MetaWorldExpertPolicy(TASK, noise=0.3, seed=5)
    assert all(np.array_equal(a.act(s), b.act(s)) for _ in range(5))
    with pytest.raises(ValueError, match="explore"):
        MetaWorldExpertPolicy(TASK, explore=1.5)


def test_expert_explore_hold_and_scale():
    s = np.zeros(39)
    pol = MetaWorldExpertPolicy(TASK, noise=0.0, seed=3, explore=1.0, explore_hold=3, explore_scale=0.5)
    acts = np.stack([pol.act(s) for _ in range(9)])
    # the same stream drawn by hand: one acceptance draw, then the uniform action, kept 3 steps
    rng = np.random.default_rng(3)
    want = []
    for _ in range(3):
        rng.random()
        e = rng.uniform(-1.0, 1.0, size=4).astype(np.float32)
        e[:3] *= np.float32(0.5)
        want += [e] * 3
    np.testing.assert_array_equal(acts, np.stack(want))
    # reseeding drops a held action: the stream starts again from its first draw
    pol.reseed(3)
    pol.act(s)
    pol.reseed(3)
    np.testing.assert_array_equal(pol.act(s), want[0])
    # hold=1, scale=1 is the plain exploration stream
    a = MetaWorldExpertPolicy(TASK, noise=0.2, seed=5, explore=0.5)
    b = MetaWorldExpertPolicy(TASK, noise=0.2, seed=5, explore=0.5, explore_hold=1, explore_scale=1.0)
    assert all(np.array_equal(a.act(s), b.act(s)) for _ in range(20))
    with pytest.raises(ValueError, match="explore_hold"):
        MetaWorldExpertPolicy(TASK, explore=0.5, explore_hold=0)
    with pytest.raises(ValueError, match="explore_scale"):
        MetaWorldExpertPolicy(TASK, explore=0.5, explore_scale=0.0)


def test_episode_seeds_disjoint():
    seeds = {split: {episode_seed(s, k, split, i) for s in (0, 1) for k in range(6) for i in range(100)}
             for split in ("train", "test", "val")}
    assert all(len(v) == 1200 for v in seeds.values())
    assert not seeds["train"] & seeds["test"] and not seeds["val"] & (seeds["train"] | seeds["test"])
    # the largest train / test seed of the largest base seed is still below every val seed
    assert episode_seed(99_999, 999, "test", 4_999) < episode_seed(0, 0, "val", 0) == 10**12
    with pytest.raises(ValueError, match="seed < 100000"):
        episode_seed(100_000, 0, "train", 0)


def _split_digest(root, split, skip=()):
    """SHA-256 over (relative path, SHA-256 of the bytes) of every file of one split but ``skip``, in path order."""
    h = hashlib.sha256()
    for p in sorted((Path(root) / split).rglob("*")):
        if p.is_file() and p.name not in skip:
            h.update(p.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def test_val_episodes_leave_train_and_test_as_they_were(tmp_path):
    kw = dict(tasks=["reach", "push"], episodes_per_task=2, test_episodes_per_task=1, max_steps=3, explore=0.5,
              progress=False)
    root = collect_metaworld(tmp_path / "mw", **kw)  # 2 val episodes per task by default
    # digests of this collection's train / test files but the rendered frames (a renderer may differ),
    # computed with the library at commit 2cef7c7, before collections had a val split
    assert _split_digest(root, "train", skip=("pixels.memmap",)) == \
        "4390aa0a79994ba072b98e14d76c556966655b16c0bf536f6c79caab61404700"
    assert _split_digest(root, "test", skip=("pixels.memmap",)) == \
        "0807bfdae00b6ed37d4ac000e427f51de76c107cd254344714f9d42197ae9fc2"
    val = TrajectoryDataset(root, "val")
    assert val.n_episodes == 4 and val.data["task"].tolist() == [0] * 3 + [0] * 3 + [1] * 3 + [1] * 3
    seeds = val.metadata["info"]["episode_seeds"]
    assert seeds["val"] == {"reach": [10**12, 10**12 + 1], "push": [10**12 + 10**4, 10**12 + 10**4 + 1]}
    # the frames too: the same with no val split and with more val episodes
    for n_val in (0, 3):
        other = collect_metaworld(tmp_path / f"mw{n_val}", **kw, val_episodes_per_task=n_val)
        for split in ("train", "test"):
            assert _split_digest(other, split) == _split_digest(root, split)
    assert not (tmp_path / "mw0" / "val").exists()
    assert TrajectoryDataset(tmp_path / "mw3", "val").n_episodes == 6


def test_tiny_collection(tmp_path):
    kw = dict(tasks=["reach", TASK], episodes_per_task=1, test_episodes_per_task=1, max_steps=4,
              image_size=32, noise=0.1, seed=0, progress=False)
    root = collect_metaworld(tmp_path / "mw", **kw)
    train = TrajectoryDataset(root, "train")
    test = TrajectoryDataset(root, "test")
    assert train.source == "metaworld" and len(train) == 8 and train.n_episodes == 2 and len(test) == 8
    d = train.data
    assert d["pixels"].shape == (8, 3, 32, 32) and d["pixels"].dtype == torch.uint8
    assert d["action"].shape == (8, 4) and d["action"].abs().max() <= 1.0
    assert d["next", "success"].shape == (8, 1) and d["next", "success"].dtype == torch.bool
    assert d["task"].dtype == torch.int64 and d["task"].tolist() == [0] * 4 + [1] * 4
    assert d["state"].shape == (8, 39) and d["next", "state"].shape == (8, 39)
    assert d["next", "truncated"].squeeze(-1).tolist() == [False, False, False, True] * 2
    # consecutive frames line up
    assert torch.equal(d["next", "pixels"][:3], d["pixels"][1:4])
    info = train.metadata["info"]
    assert info["tasks"] == ["reach", TASK] and info["frames_per_second"] > 0
    assert set(info["success_rate"]) == {"train", "test", "val"}
    seeds = info["episode_seeds"]
    assert not set(sum(seeds["train"].values(), [])) & set(sum(seeds["test"].values(), []))
    # train and test start elsewhere
    assert not torch.equal(train.data["state"][0], test.data["state"][0])
    assert train.replay_buffer(batch_size=2, slice_len=2).sample()["pixels"].shape == (2, 2, 3, 32, 32)

    # same seed, same data; a different seed, different data
    again = TrajectoryDataset(collect_metaworld(tmp_path / "mw2", **kw), "train")
    assert torch.equal(again.data["pixels"], d["pixels"]) and torch.equal(again.data["action"], d["action"])
    with pytest.raises(FileExistsError):
        collect_metaworld(tmp_path / "mw", **kw)


def test_collection_cli_holds_exploratory_actions(tmp_path):
    from coco_rl.data.metaworld import main

    root = main(["--root", str(tmp_path / "held"), "--tasks", TASK, "--episodes", "1", "--test-episodes", "0",
                 "--max-steps", "6", "--image-size", "16", "--explore", "1", "--explore-hold", "2",
                 "--explore-scale", "0.5", "--quiet"])
    ds = TrajectoryDataset(root, "train")
    a = ds.data["action"]
    assert torch.equal(a[0::2], a[1::2]) and not torch.equal(a[0], a[2])  # pairs of one draw each
    assert a[:, :3].abs().max() <= 0.5
    info = ds.metadata["info"]
    assert info["explore_hold"] == 2 and info["explore_scale"] == 0.5
    with pytest.raises(ValueError, match="explore_hold"):
        collect_metaworld(tmp_path / "bad", tasks=[TASK], explore=0.5, explore_hold=0, progress=False)


def test_paper_tasks_have_experts():
    from metaworld.policies import ENV_POLICY_MAP

    assert len(PAPER_TASKS) == 6
    assert all(f"{t}-v3" in ENV_POLICY_MAP for t in PAPER_TASKS)


def test_action_repeat_equals_repeated_steps():
    # one step of action_repeat=2 is two simulator steps under the same action: the same state
    # and frame as two steps of the plain env, the rewards summed, one rendered frame
    slow = MetaWorldPixelEnv("reach", seed=3, max_steps=4)
    fast = MetaWorldPixelEnv("reach", seed=3, max_steps=2, action_repeat=2)
    try:
        action = torch.tensor([0.5, -0.3, 0.2, 0.0])
        s, f = slow.reset(), fast.reset()
        assert torch.equal(s["pixels"], f["pixels"])
        for _ in range(2):
            f = fast.step(f.set("action", action))["next"]
            s1 = slow.step(s.set("action", action))["next"]
            s2 = slow.step(s1.clone().set("action", action))["next"]
            assert torch.allclose(f["state"], s2["state"])
            assert torch.equal(f["pixels"], s2["pixels"])
            assert torch.allclose(f["reward"], s1["reward"] + s2["reward"])
            assert bool(f["success"]) == bool(s1["success"] | s2["success"])
            s = s2
        assert bool(f["truncated"]) and not bool(s1["truncated"])  # 2 agent steps = 4 simulator steps
        with pytest.raises(ValueError, match="action_repeat must be positive, got 0"):
            MetaWorldPixelEnv("reach", action_repeat=0)
    finally:
        slow.close()
        fast.close()


def test_collection_command_runs_as_a_module_without_runpy_warning():
    # coco_rl.data must not import its metaworld module eagerly, or ``python -m`` warns
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "coco_rl.data.metaworld", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage: python -m coco_rl.data.metaworld" in out.stdout

"""The scripts of experiments/ (one-off diagnostics), each on a tiny hand-made input with the
expected values worked out by hand."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from coco_rl.data.trajectories import TrajectoryDataset, make_trajectory, write_trajectories
from coco_rl.frames import to_uint8
from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _experiment(name: str):
    """``experiments/<name>.py`` as a module."""
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BLOCKED = _experiment("blocked_moves")


# blocked_moves: where Mini-SSMB models miss, by blockage of the cell ahead


def test_measure_splits_every_action_by_the_blocked_flag(tmp_path, ssmb_test):
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)), tmp_path / "ck")
    rows = BLOCKED.measure(str(ckpt), ssmb_test, failures=str(tmp_path / "fail"))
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
    # an untrained model does not draw one agent in every frame: its failures are drawn
    assert all(r["agent_kept"] < 1.0 for r in forward)
    assert len(list((tmp_path / "fail").glob("*_forward_failures.png"))) == 1


# delta_ceiling and token_stability: what the tokenizer leaves of delta-form ARC


def test_ceiling_is_the_tokenizer_oracles_cosine(tmp_path):
    g = torch.Generator().manual_seed(0)
    traj = make_trajectory(torch.randint(0, 255, (5, 3, 64, 64), dtype=torch.uint8, generator=g), torch.rand(4, 4, generator=g) * 2 - 1)
    root = write_trajectories(tmp_path / "d", {"train": [traj], "test": [traj]}, source="toy")
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)).eval()
    save_checkpoint(model, tmp_path / "ck")
    out = _experiment("delta_ceiling").measure(str(tmp_path / "ck"), str(root), horizon=2, max_clips=10, batch=4)
    # by hand: clips of 2 steps starting at every second frame (non-overlapping), cosine of the changes
    frames = TrajectoryDataset(root, "test").data
    px = torch.cat([frames["pixels"], frames["next", "pixels"][-1:]])  # the 5 frames
    cosines = []
    with torch.no_grad():
        for t in (0, 2):
            s = px[t].float() / 255
            for k in (1, 2):
                truth = px[t + k].float() / 255
                oracle = to_uint8(model.decode(model.encode(px[t + k][None])))[0].float() / 255
                a, b = (oracle - s).flatten(), (truth - s).flatten()
                cosines.append(float(a @ b / (a.norm() * b.norm())))
    assert out["clips"] == 2
    assert abs(out["ARC_ref_ceiling"] - sum(cosines) / len(cosines)) < 1e-4


def test_token_stability_script_counts_changed_tokens_by_hand(tmp_path):
    stab = _experiment("token_stability")
    g = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 255, (4, 3, 64, 64), dtype=torch.uint8, generator=g)
    frames[2] = frames[1]  # one transition without any change
    traj = make_trajectory(frames, torch.zeros(3, 4))
    root = write_trajectories(tmp_path / "d", {"train": [traj], "test": [traj]}, source="toy")
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)).eval()
    save_checkpoint(model, tmp_path / "ck")
    rows = stab.main(["--checkpoints", str(tmp_path / "ck"), "--data", str(root), "--horizon", "1", "--stride", "1",
                      "--json", str(tmp_path / "out.json")])
    with torch.no_grad():
        z = model.encode(frames[:, None])[:, 0]  # (4, 64)
    want = float((z[1:] != z[:-1]).float().mean())
    assert rows[0]["transitions"] == 3 and abs(rows[0]["changed"] - want) < 1e-9
    # the unchanged transition's 64 patches are the only ones in the lowest bin, and keep their tokens
    assert abs(rows[0]["bins"]["[0, 1)"]["share"] - 1 / 3) < 1e-6 and rows[0]["bins"]["[0, 1)"]["changed"] == 0.0
    # FSQ digit steps of the changed tokens, from the mixed-radix digits worked out by hand
    levels = list(model.config.tokenizer.levels)

    def digits(code):
        out = []
        for lv in levels:  # the first digit varies fastest
            out.append(code % lv)
            code //= lv
        return out

    steps = [[abs(a - b) for a, b in zip(digits(int(u)), digits(int(v)))]
             for u, v in zip(z[:-1].flatten(), z[1:].flatten()) if u != v]
    got = rows[0]["fsq_steps"]
    assert abs(got["one_level_one_digit"] - sum(sum(x) == 1 for x in steps) / len(steps)) < 1e-6
    assert abs(got["at_most_one_level_per_digit"] - sum(max(x) <= 1 for x in steps) / len(steps)) < 1e-6
    assert abs(got["digits_changed"] - sum(sum(d > 0 for d in x) for x in steps) / len(steps)) < 1e-6


def test_action_sensitivity_writes_its_table(tmp_path):
    g = torch.Generator().manual_seed(1)
    traj = make_trajectory(torch.randint(0, 255, (6, 3, 64, 64), dtype=torch.uint8, generator=g),
                           torch.rand(5, 4, generator=g) * 2 - 1)
    root = write_trajectories(tmp_path / "d", {"train": [traj], "test": [traj]}, source="toy")
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)), tmp_path / "m")
    bench = _experiment("action_sensitivity")
    rows = bench.main(["--data", str(root), "--splits", "train", "test", "--checkpoints", f"m={ckpt}",
                       "--transitions", "0", "--out", str(tmp_path / "out")])
    assert [(r["label"], r["split"], r["transitions"]) for r in rows] == [("m", "train", 5), ("m", "test", 5)]
    saved = json.loads((tmp_path / "out" / "action_sensitivity.json").read_text())
    assert len(saved["rows"]) == 2 and "| m | test |" in (tmp_path / "out" / "action_sensitivity.md").read_text()


def test_reward_probe_fits_four_heads(tmp_path):
    g = torch.Generator().manual_seed(2)
    traj = make_trajectory(torch.randint(0, 255, (9, 3, 64, 64), dtype=torch.uint8, generator=g),
                           torch.rand(8, 4, generator=g) * 2 - 1, torch.rand(8, generator=g))
    root = write_trajectories(tmp_path / "d", {"train": [traj], "test": [traj]}, source="toy")
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)), tmp_path / "m")
    bench = _experiment("reward_probe")
    out = bench.main(["--data", str(root), "--checkpoint", str(ckpt), "--train", "8", "--test", "8", "--steps", "300"])
    assert out["test_variance"] == pytest.approx(float(traj["next", "reward"].var(unbiased=False)), rel=1e-5)
    # the same 8 transitions to fit and to score: a linear map of 8,192 slot values memorises them
    assert out["linear on every slot"]["test"] < 0.5 * out["test_variance"]
    assert set(out) == {"test_variance", "linear on mean of the slots", "mlp on mean of the slots",
                        "linear on every slot", "mlp on every slot"}


def test_head_gradients_splits_the_terms(tmp_path):
    g = torch.Generator().manual_seed(0)
    traj = make_trajectory(torch.randint(0, 255, (6, 3, 64, 64), dtype=torch.uint8, generator=g),
                           torch.rand(5, 4, generator=g) * 2 - 1, torch.rand(5, generator=g) * 40)
    root = write_trajectories(tmp_path / "d", {"train": [traj]}, source="toy")
    torch.manual_seed(0)
    tok = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=3)), tmp_path / "tok")
    bench = _experiment("head_gradients")
    attached = bench.main(["--data", str(root), "--tokenizer", str(tok), "--batch", "4"])
    detached = bench.main(["--data", str(root), "--tokenizer", str(tok), "--batch", "4", "--set", "detach_heads=true"])
    # the same batch and weights: the cross-entropy's gradient is the same, the reward's leaves the blocks
    assert detached["loss_ref"] == pytest.approx(attached["loss_ref"])
    assert attached["loss_reward (blocks only)"] > 0 and detached["loss_reward (blocks only)"] == 0
    assert detached["loss_reward"] > 0 and detached["loss_ref (blocks only)"] > 0


def test_mbpo_update_cost_runs_and_names_its_settings(capsys):
    cost = _experiment("mbpo_update_cost")
    cost.main(["--clip-horizons", "0", "2", "--repeats", "1", "--updates", "1"])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in lines[1:]}
    assert rows == {"0 (= horizon 10)": "11", "2": "3"}  # clip frames: context 1 + clip transitions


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
    w = _experiment("metaworld_lag").fit(str(root))
    assert w[0] == pytest.approx([2000.0] * 3, abs=1e-3) and w[1] == pytest.approx([5000.0] * 3, abs=1e-3)
    assert w[2] == pytest.approx([0.0] * 3, abs=1e-3)


# frame_consistency: the two slots a forward move can change

CONSISTENCY = _experiment("frame_consistency")


@pytest.mark.parametrize("predict", ["truth", "copy"])
def test_slot_reading_of_an_oracle_and_of_a_copy(monkeypatch, ssmb_test, predict):
    """A model whose imagination is the tokenizer's code of the true forward branch has no
    slot wrong; one that copies the current frame is right on every blocked state (nothing
    moves: the true frame is the current one, pixel for pixel)."""
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)).eval()
    fwd = model.algebra.names.index("forward")
    by_context = {}
    for i in range(len(ssmb_test)):
        b = ssmb_test.branch_batch([i])
        key = model.encode(b["context", "pixels"])[0, -1]
        by_context[tuple(key.tolist())] = model.encode(b["branches", "pixels"][:, fwd])[0] if predict == "truth" else key

    def imagine(ctx, act, decode=False):
        return {"tokens": torch.stack([by_context[tuple(c[-1].tolist())] for c in ctx])[:, None]}

    monkeypatch.setattr(model, "imagine", imagine)
    monkeypatch.setattr(CONSISTENCY, "load_checkpoint", lambda path: model)
    rows = {r["states"]: r for r in CONSISTENCY.slot_reading("oracle", ssmb_test, batch=7)}
    blocked = int(ssmb_test.data["blocked"][:].sum())
    assert rows["blocked"]["n"] == blocked and rows["free"]["n"] == len(ssmb_test) - blocked
    assert rows["blocked"]["a_wrong"] == rows["blocked"]["b_wrong"] == rows["blocked"]["one_wrong"] == 0.0
    if predict == "truth":
        assert rows["free"]["a_wrong"] == rows["free"]["b_wrong"] == rows["free"]["one_wrong"] == 0.0
    assert all(0.0 <= r[k] <= 1.0 for r in rows.values() for k in ("p_a", "p_b", "p_ab"))

"""benchmarks/delta_ceiling.py on a toy trajectory dataset: the oracle ceiling by hand."""

import importlib.util
from pathlib import Path

import torch

from coco_rl.data.trajectories import TrajectoryDataset, make_trajectory, write_trajectories
from coco_rl.frames import to_uint8
from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("delta_ceiling", ROOT / "benchmarks" / "delta_ceiling.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def test_ceiling_is_the_tokenizer_oracles_cosine(tmp_path):
    g = torch.Generator().manual_seed(0)
    traj = make_trajectory(torch.randint(0, 255, (5, 3, 64, 64), dtype=torch.uint8, generator=g), torch.rand(4, 4, generator=g) * 2 - 1)
    root = write_trajectories(tmp_path / "d", {"train": [traj], "test": [traj]}, source="toy")
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)).eval()
    save_checkpoint(model, tmp_path / "ck")
    out = bench.measure(str(tmp_path / "ck"), str(root), horizon=2, max_clips=10, batch=4)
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
    spec2 = importlib.util.spec_from_file_location("token_stability", ROOT / "benchmarks" / "token_stability.py")
    stab = importlib.util.module_from_spec(spec2)
    spec2.loader.exec_module(stab)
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

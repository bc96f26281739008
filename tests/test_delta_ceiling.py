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

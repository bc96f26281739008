import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from coco_rl.envs import CoCoWorldModelEnv
from coco_rl.training import parse_overrides, run

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "train_worldmodel.py"


def debug_args(tmp_path, *extra):
    return ["preset=debug", f"out={tmp_path / 'out'}", f"data_dir={tmp_path / 'data'}", "progress=false", *extra]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recipe")
    out = subprocess.run([sys.executable, str(RECIPE), *debug_args(tmp)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return tmp, out.stdout


def test_smoke_writes_everything(smoke):
    tmp, stdout = smoke
    out = tmp / "out"
    assert "ARC_ref" in stdout and "checkpoint:" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "DE", "DE_mse", "PSNR", "SSIM"):
        assert key in metrics["final"]
    assert [h["step"] for h in metrics["history"]] == [0, 6, 12]
    for name in ("curves.png", "predictions.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((out / "logs").rglob("*.csv"))
    env = CoCoWorldModelEnv(out / "checkpoint")
    frames = torch.zeros(1, 3, 64, 64, dtype=torch.uint8)
    assert env.rollout(2, tensordict=env.context(frames), auto_reset=False).batch_size == (2,)


def test_resume_continues_from_saved_state(smoke, tmp_path):
    tmp, _ = smoke
    # reuse the generated dataset; a short run, then a resumed longer one
    base = ["preset=debug", f"out={tmp_path / 'out'}", f"data_dir={tmp / 'data'}", "progress=false", "loss=msc2"]
    first = run(parse_overrides(base + ["steps=6"]))
    assert first["meta"]["steps"] == 6
    model_state = tmp_path / "out" / "train_state"
    step, history, _ = _load_state_probe(model_state)
    assert step == 6
    second = run(parse_overrides(base + ["steps=12", "resume=true"]))
    assert second["meta"]["resumed_from"] == 6 and second["meta"]["tokenizer"] == "reused"
    assert [h["step"] for h in second["history"]] == [0, 6, 12]


def _load_state_probe(path):
    state = json.loads((path / "state.json").read_text())
    return state["step"], state["history"], state["meta"]


def test_bad_options():
    with pytest.raises(ValueError, match="unknown option"):
        parse_overrides(["colour=red"])
    with pytest.raises(ValueError, match="expected int"):
        parse_overrides(["steps=many"])
    with pytest.raises(ValueError, match="loss="):
        parse_overrides(["loss=dreamer"])
    with pytest.raises(ValueError, match="unknown preset"):
        parse_overrides(["preset=huge"])
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["steps"])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_cpu_processes(smoke, tmp_path):
    tmp, _ = smoke
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(RECIPE), "preset=debug", f"out={tmp_path / 'ddp'}",
           f"data_dir={tmp / 'data'}", "progress=false", "steps=4", "tokenizer_steps=3", "eval_every=0"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert metrics["meta"]["world_size"] == 2 and metrics["meta"]["steps"] == 4


def test_init_warm_starts_from_a_checkpoint(smoke, tmp_path):
    tmp, _ = smoke
    from coco_rl.models import load_checkpoint

    base = ["preset=debug", f"data_dir={tmp / 'data'}", "progress=false", "eval_every=0"]
    pre = load_checkpoint(tmp / "out" / "checkpoint")
    # zero steps of fine-tuning: the model is exactly the checkpoint it started from
    res = run(parse_overrides(base + [f"out={tmp_path / 'ft0'}", f"init={tmp / 'out' / 'checkpoint'}", "steps=0"]))
    got = load_checkpoint(res["checkpoint"])
    for (k, a), b in zip(pre.state_dict().items(), got.state_dict().values()):
        assert torch.equal(a, b), k
    assert res["meta"]["init"] == str(tmp / "out" / "checkpoint")
    # a few steps with the counterfactual ramp and a sub-batch change the weights
    res = run(parse_overrides(base + [f"out={tmp_path / 'ft'}", f"init={tmp / 'out' / 'checkpoint'}", "steps=3",
                                      "cf_warmup=2", "cf_fraction=0.5"]))
    moved = load_checkpoint(res["checkpoint"]).transformer.lm_head.weight
    assert not torch.equal(moved, pre.transformer.lm_head.weight)
    with pytest.raises(ValueError, match="differs"):
        run(parse_overrides(base + [f"out={tmp_path / 'bad'}", f"init={tmp / 'out' / 'checkpoint'}", "context_frames=2"]))


def _square_trajectories(n_episodes, steps, seed):
    """A white square moved by the (dx, dy) of a MetaWorld-style 4-D action."""
    from coco_rl.data.trajectories import make_trajectory

    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n_episodes):
        pos = torch.randint(16, 48, (2,), generator=g)
        actions = (torch.rand(steps, 4, generator=g) * 2 - 1)
        frames = torch.zeros(steps + 1, 3, 64, 64, dtype=torch.uint8)
        for t in range(steps + 1):
            x, y = pos.tolist()
            frames[t, :, y - 4 : y + 4, x - 4 : x + 4] = 255
            if t < steps:
                pos = (pos + (actions[t, :2] * 4).round().long()).clamp(8, 56)
        out.append(make_trajectory(frames, actions))
    return out


@pytest.mark.xfail(raises=ValueError, strict=False,
                   reason="eval_horizon=3 > max_frames - 1: the delta evaluation relies on CoCoWorldModel.imagine "
                          "sliding its window, which another branch adds (remove this mark once it is merged)")
def test_recipe_trains_on_a_trajectory_dataset(tmp_path):
    from coco_rl.data.trajectories import write_trajectories

    root = write_trajectories(tmp_path / "squares", {"train": _square_trajectories(6, 10, 0),
                                                     "test": _square_trajectories(2, 10, 1)}, source="metaworld")
    res = run(parse_overrides(["preset=debug", f"data={root}", f"out={tmp_path / 'out'}", "progress=false",
                               "loss=coco", "eval_horizon=3", "steps=4", "eval_every=2"]))
    final = res["final"]
    for key in ("ARC_ref", "ARC_inv", "DE", "DE_mse", "PSNR", "SSIM"):
        assert key in final and final[key] == final[key], key  # present and not NaN
    assert final["horizon"] == 3 and final["n_clips"] == 6  # 2 episodes x floor(10 / 3) windows
    assert res["columns"] == ["ARC_ref", "ARC_inv", "DE", "DE_mse", "PSNR", "SSIM"]
    assert (tmp_path / "out" / "predictions.png").read_bytes()[:4] == b"\x89PNG"
    env = CoCoWorldModelEnv(res["checkpoint"])
    assert env.action_spec.shape[-1] == 4
    with pytest.raises(ValueError, match="algebra"):
        other = write_trajectories(tmp_path / "unknown", {"train": _square_trajectories(2, 4, 2)}, source="mystery")
        run(parse_overrides(["preset=debug", f"data={other}", f"out={tmp_path / 'o2'}", "progress=false"]))

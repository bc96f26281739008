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

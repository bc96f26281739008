"""The public names of DESIGN.md ("Public names") and the README's ``coco_rl.metrics`` names."""

import importlib
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

# DESIGN.md, "Public names": name -> the module the table says defines it
DESIGN = {
    "CoCoWorldModelEnv": "coco_rl.envs.world_model_env",
    "ZeroAction": "coco_rl.transforms",
    "InverseAction": "coco_rl.transforms",
    "MirrorAction": "coco_rl.transforms",
    "MSC2Loss": "coco_rl.objectives.coco",
    "ASC2Loss": "coco_rl.objectives.coco",
    "CoCoLoss": "coco_rl.objectives.coco",
    "arc_branch": "coco_rl.metrics.controllability",
    "arc_delta": "coco_rl.metrics.controllability",
    "drift_energy": "coco_rl.metrics.controllability",
    "make_mini_ssmb": "coco_rl.data.mini_ssmb",
    "MiniSSMB": "coco_rl.data.mini_ssmb",
}


def _python(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_design_names_import_from_the_package():
    import coco_rl

    from coco_rl import ASC2Loss, CoCoLoss, CoCoWorldModelEnv, MSC2Loss  # noqa: F401  (the issue's line)

    for name, module in DESIGN.items():
        assert getattr(coco_rl, name) is getattr(importlib.import_module(module), name), name
        assert name in coco_rl.__all__ and name in dir(coco_rl), name
    for name in coco_rl.__all__:
        getattr(coco_rl, name)  # every advertised name resolves
    with pytest.raises(AttributeError, match="has no attribute 'CoCoLos'"):
        coco_rl.CoCoLos  # noqa: B018


def test_import_coco_rl_is_light():
    # a fresh interpreter: the names load on first use, not at ``import coco_rl``
    loaded = _python("import sys, coco_rl; print(sorted(m for m in ('torch', 'torchrl', 'minigrid') if m in sys.modules))")
    assert loaded == "[]"
    assert _python("from coco_rl import CoCoWorldModelEnv; import sys; print('torchrl' in sys.modules)") == "True"


@pytest.mark.parametrize("first", ["coco_rl.models", "coco_rl.envs", "coco_rl.objectives", "coco_rl.data",
                                   "coco_rl.training", "coco_rl.planning"])
def test_every_subpackage_imports_first(first):
    # without the eager package import, each subpackage is the first one loaded in some program
    assert _python(f"import {first}; from coco_rl import CoCoWorldModelEnv; print('ok')") == "ok"


def test_psnr_ssim_from_metrics():
    from coco_rl.metrics import psnr, ssim

    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0)) * 0.8
    # a constant error d gives MSE d^2, so PSNR = -10 log10(d^2) = 20 dB for d = 0.1
    assert psnr(x, x + 0.1).tolist() == pytest.approx([-10 * math.log10(0.01)] * 2, abs=1e-6)
    assert ssim(x, x).tolist() == pytest.approx([1.0, 1.0])

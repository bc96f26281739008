"""The package's layering: the metrics work on tensors and import no environment."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# imports a package and every module under it, then lists the coco_rl modules loaded
_IMPORT_ALL = """
import importlib, json, pkgutil, sys
package = importlib.import_module({package!r})
for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
    importlib.import_module(info.name)
print(json.dumps(sorted(m for m in sys.modules if m.startswith("coco_rl"))))
"""


def _modules_after_importing(package: str) -> list[str]:
    """The ``coco_rl`` modules a fresh interpreter holds after importing every module of ``package``."""
    done = subprocess.run([sys.executable, "-c", _IMPORT_ALL.format(package=package)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_metrics_import_no_env():
    loaded = _modules_after_importing("coco_rl.metrics")
    assert {"coco_rl.metrics.controllability", "coco_rl.metrics.video"} <= set(loaded)  # the walk did import them
    assert not [m for m in loaded if m.startswith("coco_rl.envs")], loaded


def test_the_check_sees_an_env_import():
    """The reference predictors (in evaluation) step the MiniGrid simulator: the same walk
    over the evaluation package finds the env module, as it would under the metrics."""
    assert "coco_rl.envs.minigrid" in _modules_after_importing("coco_rl.evaluation")

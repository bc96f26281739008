"""Continuous action bounds: the presets' check and the world-model env's spec agree."""

import pytest
import torch

from coco_rl.actions import BAIR, METAWORLD, ROBONET, ContinuousActionAlgebra
from coco_rl.envs import CoCoWorldModelEnv
from coco_rl.models import CoCoWorldModel, WorldModelConfig

# the documented ranges (docs/interventions.md; MetaWorld's action space is Box(-1, 1, (4,)))
DOCUMENTED = {"bair": (BAIR, -1.0, 1.0), "robonet": (ROBONET, -1.0, 1.0), "metaworld": (METAWORLD, -1.0, 1.0)}


@pytest.mark.parametrize("name", sorted(DOCUMENTED))
def test_preset_rejects_out_of_range_value_naming_value_and_range(name):
    algebra, low, high = DOCUMENTED[name]
    assert (algebra.low, algebra.high) == (low, high)
    ok = torch.zeros(2, 3, algebra.dim)
    ok[0, 0], ok[1, 2] = low, high  # the bounds themselves are admissible
    algebra.validate(ok)
    bad = torch.zeros(2, 3, algebra.dim)
    bad[1, 2, 1] = 50.0
    with pytest.raises(ValueError, match=r"action value 50 at index \[1, 2, 1\] \(dy\) is above the upper bound.*"
                                         r"\[-1, 1\] \(1 value\(s\) outside\)"):
        algebra.validate(bad)
    bad[1, 2, 1] = -1.5
    with pytest.raises(ValueError, match=r"action value -1.5 .* below the lower bound.*\[-1, 1\]"):
        algebra.validate(bad)


def test_bounds_come_in_pairs():
    with pytest.raises(ValueError, match="both low and high or neither"):
        ContinuousActionAlgebra(dim=1, inverse_negate=(), mirror_negate=(), zero_dims=(), low=-1.0)
    with pytest.raises(ValueError, match="low must be below high"):
        ContinuousActionAlgebra(dim=1, inverse_negate=(), mirror_negate=(), zero_dims=(), low=1.0, high=1.0)


@pytest.mark.parametrize("name", sorted(DOCUMENTED))
def test_env_spec_is_the_algebra_bounds_and_step_checks_them(name):
    algebra, low, high = DOCUMENTED[name]
    torch.manual_seed(0)
    env = CoCoWorldModelEnv(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra=name)).eval())
    spec = env.action_spec
    assert spec.shape == (algebra.dim,)
    assert spec.space.low.tolist() == [low] * algebra.dim and spec.space.high.tolist() == [high] * algebra.dim
    td = env.reset(env.context(torch.zeros(1, 3, 64, 64, dtype=torch.uint8)))
    td["action"] = torch.zeros(algebra.dim)
    td["action"][0] = 50.0
    assert not spec.is_in(td["action"])
    with pytest.raises(ValueError, match=r"action value 50 at index \[0, 0\] \(dx\) .*\[-1, 1\]"):
        env.step(td)

import pytest
import torch
import torch.nn as nn
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp
from torchrl.modules import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from coco_rl.actions import BAIR, MINIGRID
from coco_rl.envs import CoCoWorldModelEnv
from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint
from coco_rl.transforms import InverseAction, MirrorAction, ZeroAction


def model(algebra="minigrid", horizon=4, context_frames=1, double=False):
    torch.manual_seed(0)
    m = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra=algebra, horizon=horizon, context_frames=context_frames))
    if algebra != "minigrid":
        nn.init.normal_(m.transformer.action_emb.weight, std=0.3)  # let actions matter at init
    return (m.double() if double else m).eval()


def frames(*shape, seed=0):
    return torch.randint(0, 256, (*shape, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("algebra", ["minigrid", "bair", "metaworld"])
def test_check_env_specs(algebra):
    env = CoCoWorldModelEnv(model(algebra))
    check_env_specs(env, tensordict=env.context(frames(1)))
    assert env.batch_size == torch.Size([])
    if algebra == "minigrid":
        assert env.action_spec.shape == (4,)
    else:
        assert env.action_spec.shape == (4,) and float(env.action_spec.space.high[0]) == 1.0


def test_reset_requires_context_and_batches():
    env = CoCoWorldModelEnv(model())
    with pytest.raises(ValueError, match="needs real context frames"):
        env.reset()
    with pytest.raises(ValueError, match="uint8"):
        env.context(torch.zeros(1, 3, 64, 64))
    with pytest.raises(ValueError, match="leave no room"):
        env.context(frames(5))
    td = env.reset(env.context(frames(4, 1)))  # batch of 4, one context frame each
    assert td.batch_size == (4,) and torch.equal(td["pixels"], frames(4, 1)[:, 0])
    rollout = env.rollout(3, tensordict=td, auto_reset=False)
    assert rollout.batch_size == (4, 3)
    # nothing is updated in place: the start state is unchanged
    assert torch.equal(td["pixels"], frames(4, 1)[:, 0]) and (td["frames"] == 1).all()


def test_context_source_for_collectors():
    env = CoCoWorldModelEnv(model(), context_source=lambda batch: frames(*batch, 1, seed=3))
    collector = Collector(env, policy=None, frames_per_batch=6, total_frames=12)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["next", "pixels"].shape == (6, 3, 64, 64)


@pytest.mark.parametrize("context_frames", [1, 2])
def test_rollouts_identical_with_and_without_cache(context_frames):
    m = model(horizon=3, context_frames=context_frames, double=True)
    ctx = frames(2, context_frames, seed=1)
    actions = torch.nn.functional.one_hot(torch.randint(0, 4, (2, 9), generator=torch.Generator().manual_seed(2)), 4)
    outs = []
    for use_cache in (True, False):
        env = CoCoWorldModelEnv(m, use_cache=use_cache, terminate=False)
        td = env.reset(env.context(ctx))
        steps = []
        for k in range(actions.shape[1]):  # 9 steps: the window slides past max_frames
            td["action"] = actions[:, k]
            td = env.step(td)
            steps.append(td["next"].clone())
            td = step_mdp(td)
        outs.append(torch.stack(steps, 1))
        if use_cache:
            assert env.cache_hits > 0
    assert torch.equal(outs[0]["tokens"], outs[1]["tokens"])
    assert torch.equal(outs[0]["pixels"], outs[1]["pixels"])
    assert torch.allclose(outs[0]["reward"], outs[1]["reward"])
    # the first imagined frames are the world model's own open-loop imagination
    n = m.config.transformer.max_frames - context_frames
    imagined = m.imagine(m.encode(ctx), actions[:, :n])
    assert torch.equal(outs[0]["tokens"][:, :n, -1], imagined["tokens"])


@pytest.mark.parametrize(
    "make",
    [
        lambda: ZeroAction(MINIGRID),
        lambda: InverseAction(MINIGRID),
        lambda: MirrorAction(MINIGRID),
        lambda: Compose(MirrorAction(MINIGRID), InverseAction(MINIGRID), ZeroAction(MINIGRID)),
    ],
)
def test_interventions_on_world_model_env(make):
    base = CoCoWorldModelEnv(model())
    env = TransformedEnv(base, make())
    start = env.reset(base.context(frames(1)))
    check_env_specs(env, tensordict=start)
    out = env.rollout(3, tensordict=env.reset(start), auto_reset=False)
    assert out["pixels"].shape == (3, 3, 64, 64)


def test_zero_action_transform_matches_zero_rollout():
    base = CoCoWorldModelEnv(model(), terminate=False)
    start = base.context(frames(1))
    acts = torch.nn.functional.one_hot(torch.tensor([0, 2, 1]), 4)
    env = TransformedEnv(base, ZeroAction(MINIGRID))
    td = env.reset(start)
    seen = []
    for a in acts:
        td["action"] = a
        td = env.step(td)
        seen.append(td["next", "tokens"][-1])
        td = step_mdp(td)
    ref = base.model.imagine(base.model.encode(frames(1))[None], MINIGRID.zero_action(acts)[None])
    assert torch.equal(torch.stack(seen), ref["tokens"][0])


def test_cem_and_mppi_plan_over_continuous_env():
    env = CoCoWorldModelEnv(model("bair"))
    start = env.reset(env.context(frames(1)))
    cem = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=6, top_k=2)
    action = cem.planning(start.clone())
    assert action.shape == (4,) and BAIR.validate(action) is None
    rollout = env.rollout(2, cem, tensordict=start.clone(), auto_reset=False)
    assert rollout["action"].shape == (2, 4)

    class Brightness(nn.Module):
        def forward(self, pixels):
            return pixels.float().mean((-3, -2, -1)).unsqueeze(-1) / 255

    value = TensorDictModule(Brightness(), in_keys=["pixels"], out_keys=["state_value"])
    adv = TDLambdaEstimator(gamma=0.99, lmbda=0.95, value_network=value)
    mppi = MPPIPlanner(env, adv, temperature=1.0, planning_horizon=3, optim_steps=2, num_candidates=6, top_k=2)
    rollout = env.rollout(2, mppi, tensordict=start.clone(), auto_reset=False)
    assert rollout["action"].shape == (2, 4) and (rollout["action"].abs() <= 1).all()


def test_env_from_checkpoint_path(tmp_path):
    m = model()
    path = save_checkpoint(m, tmp_path / "ckpt")
    env = CoCoWorldModelEnv(path)
    start = env.context(frames(1))
    def policy(td):
        return td.set("action", torch.tensor([0, 0, 1, 0]))

    a = env.rollout(3, policy, tensordict=start, auto_reset=False)
    b = CoCoWorldModelEnv(m).rollout(3, policy, tensordict=start, auto_reset=False)
    assert torch.equal(a["next", "tokens"], b["next", "tokens"])
    with pytest.raises(Exception, match="no checkpoint"):
        CoCoWorldModelEnv(tmp_path / "nope")


def test_bad_step_inputs():
    env = CoCoWorldModelEnv(model())
    td = env.reset(env.context(frames(1)))
    td["action"] = torch.tensor([1, 1, 0, 0])
    with pytest.raises(ValueError, match="not one-hot"):
        env.step(td)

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


def model(algebra="minigrid", horizon=4, context_frames=1, double=False, refine=0):
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny", algebra=algebra, horizon=horizon, context_frames=context_frames)
    cfg.transformer.refine_layers = refine  # an intra-frame refiner of that many blocks (0: none)
    m = CoCoWorldModel(cfg)
    if algebra != "minigrid":
        nn.init.normal_(m.transformer.action_emb.weight, std=0.3)  # let actions matter at init
    return (m.double() if double else m).eval()


def frames(*shape, seed=0):
    return torch.randint(0, 256, (*shape, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("algebra,refine", [("minigrid", 0), ("bair", 0), ("metaworld", 0), ("minigrid", 1), ("metaworld", 1)])
def test_check_env_specs(algebra, refine):
    env = CoCoWorldModelEnv(model(algebra, refine=refine))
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


@pytest.mark.parametrize("context_frames,refine", [(1, 0), (2, 0), (2, 1)])
def test_rollouts_identical_with_and_without_cache(context_frames, refine):
    m = model(horizon=3, context_frames=context_frames, double=True, refine=refine)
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


class Scripted:
    """Plays ``actions [*batch, T, A]`` one step per call (TorchRL calls the policy once a step)."""

    def __init__(self, actions):
        self.actions, self.t = actions, 0

    def __call__(self, td):
        td["action"] = self.actions[..., self.t, :]
        self.t += 1
        return td


def one_hot_actions(b, t, seed):
    return torch.nn.functional.one_hot(torch.randint(0, 4, (b, t), generator=torch.Generator().manual_seed(seed)), 4)


def rig_termination(m, ctx, acts, row, step):
    """Set the termination head by hand so that, rolled out from ``ctx`` under ``acts``, only
    ``row`` terminates, at ``step``: a direction separating that step's hidden state from all others."""
    head = m.transformer.termination_head
    seen = []
    hook = head.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].clone()))
    probe = CoCoWorldModelEnv(m, use_cache=False, terminate=False)
    probe.rollout(acts.shape[1], Scripted(acts), tensordict=probe.context(ctx), auto_reset=False)
    hook.remove()
    h = torch.stack(seen, 1)  # (B, T, D)
    target = h[row, step]
    rest = torch.cat([h[:row].flatten(0, 1), h[row + 1 :].flatten(0, 1), h[row, :step]])
    w = target - rest.mean(0)
    hi, lo = float(w @ target), float((rest @ w).max())
    assert hi > lo, "no separating direction: choose other seeds"
    with torch.no_grad():
        head.weight.copy_(w[None])
        head.bias.fill_(-(hi + lo) / 2)


def test_rows_ending_at_different_times_match_rows_alone():
    m = model(horizon=3, double=True)  # max_frames 4: rows also slide past it at different times
    steps = 7
    ctx, acts = frames(3, 1, seed=1), one_hot_actions(3, steps, seed=2)
    rig_termination(m, ctx, acts, row=0, step=1)
    drawn = []

    def source(batch):
        out = frames(*batch, 1, seed=100 + len(drawn))
        drawn.append(out)
        return out

    runs = {}
    for use_cache in (True, False):
        drawn.clear()
        env = CoCoWorldModelEnv(m, use_cache=use_cache, context_source=source)
        runs[use_cache] = env.rollout(
            steps, Scripted(acts), tensordict=env.context(ctx), auto_reset=False, break_when_any_done=False
        )
    a, b = runs[True], runs[False]
    for key in (("next", "tokens"), ("next", "pixels"), ("next", "done"), "pixels", "frames"):
        assert torch.equal(a[key], b[key]), key
    done = a["next", "done"][..., 0]
    assert done[0, 1] and not done[1:].any()
    assert drawn[0].shape == (1, 1, 3, 64, 64)  # the partial reset drew context for row 0 only
    assert torch.equal(a["pixels"][0, 2], drawn[0][0, 0]) and a["frames"][:, 2, 0].tolist() == [1, 3, 3]

    def alone(start, actions):
        env = CoCoWorldModelEnv(m, use_cache=False, terminate=False)
        return env.rollout(actions.shape[1], Scripted(actions), tensordict=env.context(start), auto_reset=False)

    for r in (1, 2):
        ref = alone(ctx[r : r + 1], acts[r : r + 1])
        assert torch.equal(a["next", "tokens"][r, :, -1], ref["next", "tokens"][0, :, -1])
        assert torch.equal(a["next", "pixels"][r], ref["next", "pixels"][0])
        assert torch.allclose(a["next", "reward"][r], ref["next", "reward"][0])
    ref = alone(ctx[:1], acts[:1, :2])  # row 0 up to its termination
    assert torch.equal(a["next", "tokens"][0, :2, -1], ref["next", "tokens"][0, :, -1])
    later = done[0, 2:].nonzero()  # row 0 after its reset, up to its next termination if any
    upto = steps if not len(later) else 2 + int(later[0]) + 1
    ref = alone(drawn[0], acts[:1, 2:upto])
    assert torch.equal(a["next", "tokens"][0, 2:upto, -1], ref["next", "tokens"][0, :, -1])


def test_partial_reset_refills_only_the_rows_being_reset():
    m = model()
    calls = []

    def source(batch):
        calls.append(batch)
        return frames(*batch, 1, seed=9)

    env = CoCoWorldModelEnv(m, context_source=source, terminate=False)
    run = env.rollout(2, Scripted(one_hot_actions(3, 2, seed=4)), tensordict=env.context(frames(3, 1)), auto_reset=False)
    state = step_mdp(run[:, -1])
    state["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(state.clone())
    assert calls == [torch.Size([1])]
    assert out["frames"][:, 0].tolist() == [3, 1, 3] and out["context"][:, 0].tolist() == [1, 1, 1]
    assert torch.equal(out["pixels"][1], frames(1, 1, seed=9)[0, 0])
    for k in ("tokens", "window_action", "pixels"):
        assert torch.equal(out[k][[0, 2]], state[k][[0, 2]]), k
    # without a context_source the rows being reset take the start state the TensorDict gives them
    bare = CoCoWorldModelEnv(m)
    with pytest.raises(ValueError, match=r"rows \[1\] are being reset .* carry imagined frames"):
        bare.reset(state.clone())
    given = state.clone()
    start = bare.context(frames(1, seed=5))
    for k in ("pixels", "tokens", "window_action", "frames", "context"):
        given[k][1] = start[k]
    out = bare.reset(given.clone())
    assert torch.equal(out["tokens"], given["tokens"]) and out["frames"][:, 0].tolist() == [3, 1, 3]


def test_cache_is_not_reused_after_a_weight_update():
    m = model(double=True)
    acts = one_hot_actions(2, 4, seed=3)
    env = CoCoWorldModelEnv(m, terminate=False)
    first = env.rollout(2, Scripted(acts[:, :2]), tensordict=env.context(frames(2, 1)), auto_reset=False)
    prefix = step_mdp(first[:, -1])  # the window the held cache was built for
    with torch.no_grad():  # a training step between the two rollouts
        qkv = m.transformer.blocks[0].attn.qkv.weight
        qkv.add_(0.5 * torch.randn(qkv.shape, generator=torch.Generator().manual_seed(0), dtype=qkv.dtype))
    again = env.rollout(2, Scripted(acts[:, 2:]), tensordict=prefix.clone(), auto_reset=False)
    fresh = CoCoWorldModelEnv(m, use_cache=False, terminate=False)
    ref = fresh.rollout(2, Scripted(acts[:, 2:]), tensordict=prefix.clone(), auto_reset=False)
    assert torch.equal(again["next", "tokens"], ref["next", "tokens"])


def test_cache_key_is_not_an_alias_of_the_input():
    m = model(double=True)
    env = CoCoWorldModelEnv(m, terminate=False)
    td = env.context(frames(1, 1))
    td["action"] = torch.tensor([[0, 1, 0, 0]])
    nxt = step_mdp(env.step(td))  # the cache now holds td's context frame and the imagined frame
    other = env.context(frames(1, 1, seed=7))
    td["tokens"].copy_(other["tokens"])  # the caller reuses its input buffer
    # a window of `other`'s context and the frame imagined from the first context: no cache holds it
    edited = nxt.clone()
    w = env.max_frames
    edited["tokens"][:, w - 2] = other["tokens"][:, w - 1]
    edited["action"] = torch.tensor([[0, 0, 1, 0]])
    got = env.step(edited.clone())["next", "tokens"]
    ref = CoCoWorldModelEnv(m, use_cache=False, terminate=False).step(edited.clone())["next", "tokens"]
    assert torch.equal(got, ref)


def test_planner_candidates_share_prefixes_with_the_same_results():
    """An exhaustive planner's 4**3 candidates from one two-frame context: with shared
    prefixes the env imagines each distinct action prefix once (4 + 16 + 64 rows, counted
    by hand) and returns the same frames, rewards and plan as without sharing."""
    from coco_rl.planning import ExhaustivePlanner

    goal = frames(1, seed=3)[0]
    start_frames = frames(2, seed=1)
    results = {}
    for share in (True, False):
        env = CoCoWorldModelEnv(model(context_frames=2), share_prefixes=share)
        planner = ExhaustivePlanner(env, goal=goal, horizon=3)
        start = env.context(start_frames)
        seqs = torch.nn.functional.one_hot(torch.cartesian_prod(*[torch.arange(4)] * 3), 4)  # (64, 3, 4)
        cost = planner.rollout_cost(start, seqs)
        results[share] = (cost, planner(start)["action"], env.rows_computed)
    assert torch.equal(results[True][0], results[False][0]) and torch.equal(results[True][1], results[False][1])
    computed, requested = results[True][2]
    assert requested == results[False][2][0] == 2 * 3 * 64  # rollout_cost, then the planner's own
    assert computed == 2 * (4 + 16 + 64)

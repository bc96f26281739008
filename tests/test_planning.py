"""coco_rl.planning: the goal-image cost and the MPC planners.

The toy env moves a 2-D point by ``STEP * action`` and renders it as a 3x4x4 float image
whose channels 0 and 2 hold ``(x + 1) / 2`` and channel 1 ``(y + 1) / 2`` everywhere, so the
goal cost of a frame is exactly ``16 * (2 * (dx / 2) ** 2 + (dy / 2) ** 2) = 8 dx² + 4 dy²``:
the optimal plans below follow by hand from that closed form.
"""


import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from coco_rl.planning import (
    CategoricalCEMPlanner,
    CEMGoalPlanner,
    ExhaustivePlanner,
    GoalImageCost,
    MPPIGoalPlanner,
    correlated_noise,
    shift_plan,
)

STEP = 0.25
MOVES = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.0, 0.0]])  # +x, -x, +y, -y, noop


def render(pos: torch.Tensor) -> torch.Tensor:
    x, y = (pos[..., 0] + 1) / 2, (pos[..., 1] + 1) / 2
    img = torch.stack([x, y, x], dim=-1)[..., :, None, None]
    return img.expand(*img.shape[:-2], 4, 4).clone()


class PointEnv(EnvBase):
    """A batch-agnostic point env (``batch_size=()``, any leading batch)."""

    def __new__(cls, *args, **kwargs):
        return super().__new__(cls, *args, _batch_locked=False, **kwargs)

    def __init__(self, discrete: bool):
        super().__init__(batch_size=torch.Size([]))
        self.discrete = discrete
        self.observation_spec = Composite(pixels=Unbounded((3, 4, 4)), position=Unbounded((2,)), shape=())
        self.action_spec = OneHot(5, dtype=torch.long) if discrete else Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        self.seen = []  # every action batch stepped
        self.first_strides = []  # the position's strides at each call's first step

    def start(self, pos=(0.0, 0.0)) -> TensorDict:
        p = torch.tensor(pos)
        f = torch.zeros(*p.shape[:-1], 1, dtype=torch.bool)
        return TensorDict(position=p, pixels=render(p), done=f, terminated=f.clone(), truncated=f.clone(),
                          batch_size=p.shape[:-1])

    def _reset(self, tensordict=None, **kwargs):
        return self.start()

    def _step(self, td):
        a = td["action"]
        self.seen.append(a.clone())
        self.first_strides.append(td["position"].stride())
        move = MOVES[a.argmax(-1)] if self.discrete else a
        pos = td["position"] + STEP * move
        f = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
        return TensorDict(position=pos, pixels=render(pos), reward=torch.zeros(*td.batch_size, 1),
                          done=f, terminated=f.clone(), truncated=f.clone(), batch_size=td.batch_size)

    def _set_seed(self, seed):
        pass


# ------------------------------------------------------------------------------ cost
def test_goal_cost_by_hand():
    goal = torch.full((3, 1, 2), 255, dtype=torch.uint8)  # white, as uint8 -> 1.0
    frames = torch.stack([torch.zeros(3, 1, 2), torch.full((3, 1, 2), 0.5)])  # T = 2
    rollout = TensorDict({"next": {"pixels": frames.expand(2, 2, 3, 1, 2)}}, batch_size=[2, 2])
    per_step, total = GoalImageCost(goal)(rollout)
    # 6 values of 1 -> 6; 6 values of 0.25 -> 1.5; the plan: 7.5
    assert per_step.shape == (2, 2, 1) and total.shape == (2, 1)
    assert per_step[0].flatten().tolist() == [6.0, 1.5] and total.flatten().tolist() == [7.5, 7.5]
    assert rollout["next", "goal_cost"].shape == (2, 2, 1)
    # uint8 frames are divided by 255: 128 vs 0 -> (128/255)^2 per value
    c = GoalImageCost(torch.zeros(3, 1, 1)).frame_cost(torch.full((3, 1, 1), 128, dtype=torch.uint8))
    assert c.shape == (1,) and c.item() == pytest.approx(3 * (128 / 255) ** 2)
    # one goal per leading row
    goals = torch.stack([torch.zeros(3, 1, 2), torch.ones(3, 1, 2)])
    _, total = GoalImageCost()(rollout, goal=goals)
    assert total.flatten().tolist() == [1.5, 7.5]


def test_tiled_goal_cost_counts_the_differing_tiles_by_hand():
    goal = torch.zeros(3, 16, 16)  # four 8x8 tiles
    frame = goal.clone()
    frame[:, :8, :8] = 0.2    # every value off by 0.2: mean squared difference 0.04 > 0.01, counts
    frame[:, 8:, 8:] = 0.05   # 0.0025 < 0.01: rendering noise, does not
    frame[0, 0, 8] = 1.0      # one value of 192 off by 1: mean 1 / 192 = 0.0052, does not
    cost = GoalImageCost(goal, tile=8, tile_threshold=0.01)
    assert cost.frame_cost(frame).item() == 3 * 8 * 8
    assert GoalImageCost(goal, tile=8, tile_threshold=0.004).frame_cost(frame).item() == 2 * 3 * 8 * 8
    # VP²'s sum on the same frame: 64 x 3 x 0.04 + 64 x 3 x 0.0025 + 1
    assert GoalImageCost(goal).frame_cost(frame).item() == pytest.approx(64 * 3 * 0.04 + 64 * 3 * 0.0025 + 1)
    # batched frames, a uint8 goal, and the per-step form through a rollout
    frames = torch.stack([goal, frame, torch.ones(3, 16, 16)])
    per_step, total = GoalImageCost((goal * 255).to(torch.uint8), tile=8)(TensorDict({"next": {"pixels": frames}}, [3]))
    assert per_step.flatten().tolist() == [0.0, 192.0, 768.0] and total.tolist() == [960.0]
    with pytest.raises(ValueError, match="do not split into tiles of 8x8"):
        GoalImageCost(torch.zeros(3, 12, 16), tile=8).frame_cost(torch.zeros(3, 12, 16))
    with pytest.raises(ValueError, match="tile must be a whole number"):
        GoalImageCost(tile=-8)
    with pytest.raises(ValueError, match="tile_threshold must be in"):
        GoalImageCost(tile=8, tile_threshold=1.5)


def test_goal_cost_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"\[3, H, W\].*\(2, 4, 4\)"):
        GoalImageCost(torch.zeros(2, 4, 4))
    with pytest.raises(TypeError, match="uint8.*torch.int32"):
        GoalImageCost(torch.zeros(3, 4, 4, dtype=torch.int32))
    cost = GoalImageCost(torch.zeros(3, 4, 4))
    with pytest.raises(ValueError, match=r"\(5, 3, 8, 8\).*\(3, 4, 4\)"):
        cost.frame_cost(torch.zeros(5, 3, 8, 8))
    with pytest.raises(KeyError, match="pixels"):
        cost(TensorDict({}, batch_size=[2]))
    with pytest.raises(ValueError, match="no goal"):
        GoalImageCost().frame_cost(torch.zeros(3, 4, 4))


def test_correlated_noise_and_shift_closed_forms():
    g = torch.Generator().manual_seed(0)
    n = correlated_noise((40000, 3), 0.5, time_dim=1, generator=g)
    corr = torch.corrcoef(n.T)
    assert corr[0, 1].item() == pytest.approx(0.5, abs=0.03)  # beta
    assert corr[0, 2].item() == pytest.approx(0.25, abs=0.03)  # beta ** 2
    assert n.std(0).tolist() == pytest.approx([1.0, 1.0, 1.0], abs=0.03)
    plan = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]])  # [B, H, A]
    assert shift_plan(plan, time_dim=-2).tolist() == [[[3.0, 4.0], [5.0, 6.0], [5.0, 6.0]]]


# --------------------------------------------------------------------------- discrete
GOAL_D = (0.5, -0.25)  # two +x steps and one -y step away


def test_exhaustive_finds_the_hand_computed_optimum():
    env = PointEnv(discrete=True)
    planner = ExhaustivePlanner(env, goal=render(torch.tensor(GOAL_D)), horizon=3)
    action = planner(env.start())["action"]
    # by hand (cost 8 dx² + 4 dy² per frame): +x (0.75), +x (0.25), -y (0) = 1.0; every other
    # sequence costs more (+x, -y, +x: 0.75 + 0.5 + 0 = 1.25; a first -y alone costs 2)
    assert planner.plan.tolist() == [0, 0, 3]
    assert planner.costs.min().item() == pytest.approx(1.0)
    assert planner.costs.shape == (125,) and int((planner.costs < 1.0 + 1e-6).sum()) == 1
    assert action.tolist() == [1, 0, 0, 0, 0]
    # the candidates shared the start state: stride 0 along the candidate dim at the first step
    assert env.first_strides[0][0] == 0


def test_exhaustive_on_a_batch_of_starts():
    env = PointEnv(discrete=True)
    planner = ExhaustivePlanner(env, goal=render(torch.tensor(GOAL_D)), horizon=2)
    action = planner(env.start([[0.0, 0.0], [0.5, 0.5]]))["action"]  # row 1 is right above the goal
    assert action.shape == (2, 5)
    assert action.argmax(-1).tolist() == [0, 3]  # +x; -y


def test_categorical_cem_matches_exhaustive():
    env = PointEnv(discrete=True)
    goal = render(torch.tensor(GOAL_D))
    exhaustive = ExhaustivePlanner(env, goal=goal, horizon=3)(env.start())["action"]
    torch.manual_seed(0)
    planner = CategoricalCEMPlanner(env, goal=goal, horizon=3, samples=200, iterations=3, elites=10)
    assert torch.equal(planner(env.start())["action"], exhaustive)
    assert planner.plan.shape == (3, 5) and planner.plan.sum(-1).tolist() == pytest.approx([1.0] * 3)
    assert planner.plan[..., 0, :].argmax().item() == 0
    mode = CategoricalCEMPlanner(env, goal=goal, horizon=3, samples=200, elites=10, execute="mode", seed=0)
    assert torch.equal(mode(env.start())["action"], exhaustive)


class WalledPointEnv(PointEnv):
    """The point env with a wall at x = 0: a +x move from x >= 0 leaves the point where it is."""

    def _step(self, td):
        out = super()._step(td)
        blocked = (td["action"].argmax(-1) == 0) & (td["position"][..., 0] >= 0)
        pos = torch.where(blocked[..., None], td["position"], out["position"])
        return out.update({"position": pos, "pixels": render(pos)})


def test_categorical_cem_tie_tolerance_draws_among_near_ties():
    env = PointEnv(discrete=True)
    planner = CategoricalCEMPlanner(env, goal=render(torch.tensor(GOAL_D)), horizon=2, tie_tolerance=0.01, seed=0)
    cost = torch.tensor([[2.0, 1.0, 1.005, 1.02, 1.0]])  # within 1% of the best 1.0: samples 1, 2 and 4
    gen = torch.Generator().manual_seed(0)
    picks = [int(planner._pick_best(cost, 1, gen)) for _ in range(300)]
    assert set(picks) == {1, 2, 4} and all(abs(picks.count(i) - 100) < 35 for i in (1, 2, 4))
    planner.config.tie_tolerance = 0.0
    assert int(planner._pick_best(cost, 1, gen)) == 1  # the first lowest, as before
    with pytest.raises(ValueError, match="tie_tolerance must be >= 0"):
        CategoricalCEMPlanner(env, horizon=2, tie_tolerance=-0.1)
    # plans still reach the hand-computed optimum where the costs are not near-ties
    goal = render(torch.tensor(GOAL_D))
    exhaustive = ExhaustivePlanner(env, goal=goal, horizon=3)(env.start())["action"]
    tolerant = CategoricalCEMPlanner(env, goal=goal, horizon=3, samples=200, iterations=3, elites=10, seed=0,
                                     tie_tolerance=1e-6)
    assert torch.equal(tolerant(env.start())["action"], exhaustive)


def test_discrete_planners_refuse_continuous_specs():
    with pytest.raises(TypeError, match="one-hot"):
        ExhaustivePlanner(PointEnv(discrete=False), horizon=2)
    with pytest.raises(TypeError, match="continuous"):
        CEMGoalPlanner(PointEnv(discrete=True), horizon=2)


# ------------------------------------------------------------------------- continuous
GOAL_C = (0.5, -0.3)  # by hand: x moves +1, +1, 0; y moves -1, -0.2, 0 -> first action (1, -1)


def test_cem_moves_toward_the_goal_within_bounds():
    env = PointEnv(discrete=False)
    torch.manual_seed(0)
    planner = CEMGoalPlanner(env, goal=render(torch.tensor(GOAL_C)), horizon=3)
    action = planner(env.start())["action"]
    assert action.shape == (2,)
    assert action[0] > 0.5 and action[1] < -0.5
    seen = torch.cat(env.seen)
    assert seen.min() >= -1.0 and seen.max() <= 1.0 and seen.shape == (3 * 3 * 200, 2)
    # the plan beats doing nothing (3 frames of 8 * 0.25 + 4 * 0.09 = 2.36) by far; optimum 0.51
    cost = planner.rollout_cost(env.start(), planner.plan[None]).item()
    assert 0.51 - 1e-4 <= cost < 1.5
    mean = CEMGoalPlanner(env, goal=render(torch.tensor(GOAL_C)), horizon=3, execute="mean", seed=1)
    a = mean(env.start())["action"]
    assert a[0] > 0 and a[1] < 0


def test_mppi_warm_start_shifts_the_plan():
    env = PointEnv(discrete=False)
    planner = MPPIGoalPlanner(env, goal=render(torch.tensor(GOAL_C)), horizon=4, samples=32, seed=0)
    planner(env.start())
    assert torch.equal(planner.init_plan, torch.zeros(4, 2))  # the bounds' midpoint
    first = planner.plan.clone()
    planner(env.start())
    expected = torch.stack([first[1], first[2], first[3], first[3]])
    assert torch.equal(planner.init_plan, expected)
    planner.reset()
    planner(env.start())
    assert torch.equal(planner.init_plan, torch.zeros(4, 2))


def test_mppi_moves_toward_the_goal_with_a_sharp_temperature():
    env = PointEnv(discrete=False)
    planner = MPPIGoalPlanner(env, goal=render(torch.tensor(GOAL_C)), horizon=3, gamma=50.0, seed=0)
    action = planner(env.start())["action"]
    assert action[0] > 0 and action[1] < 0
    seen = torch.cat(env.seen)
    assert seen.min() >= -1.0 and seen.max() <= 1.0


def test_goal_from_the_tensordict_wins():
    env = PointEnv(discrete=True)
    planner = ExhaustivePlanner(env, goal=render(torch.tensor(GOAL_D)), horizon=1)
    start = env.start()
    start["goal_pixels"] = render(torch.tensor([-0.25, 0.0]))  # one -x step away
    assert planner(start)["action"].argmax().item() == 1
    with pytest.raises(TypeError, match="unknown"):
        ExhaustivePlanner(env, horizn=2)


# -------------------------------------------------------------------- the world model
def test_planners_on_the_world_model_env():
    from coco_rl.envs import CoCoWorldModelEnv
    from coco_rl.models import CoCoWorldModel, WorldModelConfig

    torch.manual_seed(0)
    env = CoCoWorldModelEnv(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=3)))
    start = env.context(torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8))
    goal = torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8)
    planner = CategoricalCEMPlanner(env, goal=goal, horizon=2, samples=8, elites=2, iterations=2)
    out = planner(start)
    action = out["action"]
    assert action.shape == (4,) and action.dtype == torch.long and action.sum().item() == 1
    assert set(action.tolist()) <= {0, 1}
    assert "next" not in start.keys()  # the start state is left alone


def test_cem_and_mppi_on_a_continuous_world_model_env():
    from coco_rl.envs import CoCoWorldModelEnv
    from coco_rl.models import CoCoWorldModel, WorldModelConfig

    torch.manual_seed(0)
    env = CoCoWorldModelEnv(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="bair", horizon=3)))
    start = env.context(torch.randint(0, 256, (2, 1, 3, 64, 64), dtype=torch.uint8))  # two starts
    goal = torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8)
    for planner in (CEMGoalPlanner(env, goal=goal, horizon=2, samples=8, elites=2, iterations=2, seed=0),
                    MPPIGoalPlanner(env, goal=goal, horizon=2, samples=8, seed=0)):
        action = planner(start)["action"]
        assert action.shape == (2, 4) and action.dtype == torch.float32
        assert action.min() >= -1.0 and action.max() <= 1.0
        assert planner.plan.shape == (2, 2, 4)


def test_mppi_weights_by_hand():
    env = PointEnv(discrete=False)
    goal = torch.tensor(GOAL_C)
    planner = MPPIGoalPlanner(env, goal=render(goal), horizon=1, samples=6, gamma=0.7, seed=3)
    planner(env.start())
    a = env.seen[0]  # the 6 candidates' single actions
    d = STEP * a - goal  # the frame's offset from the goal
    score = -(8 * d[:, 0] ** 2 + 4 * d[:, 1] ** 2)
    w = torch.exp(0.7 * (score - score.max()))
    assert torch.allclose(planner.plan[0], (w[:, None] * a).sum(0) / w.sum(), atol=1e-6)

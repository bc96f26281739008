"""The delta evaluation on toy worlds whose exact predictor is known in closed form.

The "displacement" world: uint8 frames ``s_{t+1} = s_t + M a_t`` with a fixed integer matrix
``M`` ``[3 * 12 * 12, A]`` (the frame change is linear in the action), so the perfect predictor
is ``ŝ_{t+k} = s_t + M (a_t + .. + a_{t+k-1})`` and every expected ARC follows by hand.
"""

import pytest
import torch

from coco_rl.actions import METAWORLD, MINIGRID
from coco_rl.data import TrajectoryDataset
from coco_rl.data.trajectories import make_trajectory, write_trajectories
from coco_rl.evaluation import delta

SHAPE = (3, 12, 12)
D = 3 * 12 * 12


def _matrix(columns: int, zero_cols=(), seed=0) -> torch.Tensor:
    m = torch.randint(-1, 2, (D, columns), generator=torch.Generator().manual_seed(seed))
    m[:, list(zero_cols)] = 0
    return m


def _world(actions: list[torch.Tensor], m: torch.Tensor) -> list:
    """Trajectories stepped one transition at a time from a grey frame."""
    trajs = []
    for acts in actions:
        s = torch.full((D,), 128, dtype=torch.int64)
        frames = [s]
        for a in acts:
            s = s + m @ a.round().long()
            frames.append(s)
        f = torch.stack(frames)
        assert f.min() >= 0 and f.max() <= 255
        trajs.append(make_trajectory(f.to(torch.uint8).view(-1, *SHAPE), acts))
    return trajs


class Perfect:
    """The closed-form predictor of the displacement world (ignores the dataset entirely)."""

    def __init__(self, m):
        self.m = m

    def __call__(self, context, actions, **_):
        s = context[:, -1].reshape(len(context), D).long()  # s_t
        moved = s[:, None] + torch.einsum("da,nka->nkd", self.m, actions.round().long()).cumsum(1)
        assert moved.min() >= 0 and moved.max() <= 255
        return moved.to(torch.uint8).view(*actions.shape[:2], *SHAPE)


def _continuous_world(tmp_path, n_episodes=4, steps=16):
    g = torch.Generator().manual_seed(1)
    actions = []
    for _ in range(n_episodes):
        a = torch.randint(-1, 2, (steps, 4), generator=g).float()
        a[:, 3] = torch.randint(0, 2, (steps,), generator=g).float() * 2 - 1  # gripper: moves nothing here
        actions.append(a)
    m = _matrix(4, zero_cols=(3,))
    root = write_trajectories(tmp_path / "displacement", {"test": _world(actions, m)}, source="toy")
    return TrajectoryDataset(root, "test"), actions, m


@pytest.mark.parametrize("k", [1, 4, 8])
def test_perfect_predictor_scores_one(tmp_path, k):
    ds, actions, m = _continuous_world(tmp_path)
    t = delta.evaluate(Perfect(m), ds, horizon=k, algebra=METAWORLD, context_frames=1, progress=False)
    assert t["n_clips"] == 4 * (16 // k)
    assert t["ARC_ref"] == pytest.approx(1.0, abs=1e-12) and t["ARC_inv"] == pytest.approx(1.0, abs=1e-12)
    assert t["DE"] == 0.0 and t["arc_inv_steps_excluded"] == 0
    assert t["arc_inv_pairs"] == t["arc_pairs"] > 0


@pytest.mark.parametrize("k", [1, 4, 8])
def test_action_blind_predictor(tmp_path, k):
    ds, actions, m = _continuous_world(tmp_path)
    drift = m @ torch.tensor([1, 0, 0, 0])  # the same displacement per step, whatever the action

    def blind(context, acts, **_):
        s = context[:, -1].reshape(len(context), D).long()
        steps = torch.arange(1, acts.shape[1] + 1)
        return (s[:, None] + steps[None, :, None] * drift).clamp(0, 255).to(torch.uint8).view(*acts.shape[:2], *SHAPE)

    t = delta.evaluate(blind, ds, horizon=k, algebra="metaworld", context_frames=1, progress=False)
    # by hand: cos(k * drift, M (a_t + .. + a_{t+k-1})) over the non-overlapping windows
    cosines = []
    for acts in actions:
        for start in range(0, 16 - k + 1, k):
            total = torch.zeros(D, dtype=torch.float64)
            for j in range(k):
                total = total + (m @ acts[start + j].long()).double()
                if total.norm() > 0:
                    cosines.append(float(drift.double() @ total / (drift.double().norm() * total.norm())))
    assert t["arc_pairs"] == len(cosines)
    assert t["ARC_ref"] == pytest.approx(sum(cosines) / len(cosines))
    assert t["ARC_inv"] == pytest.approx(-t["ARC_ref"])
    assert abs(t["ARC_ref"]) > 0.01  # the known value is not a trivial zero


def test_undefined_inverse_drops_the_rest_of_the_clip(tmp_path):
    # MiniGrid actions (one-hot): left / right undo each other, forward has no inverse
    l, r, f, n = torch.eye(4)
    acts = torch.stack([l, f, r, l, r, l, n, r])  # clips of 4: [l f r l] and [r l noop r]
    m = _matrix(4, zero_cols=(3,), seed=2)
    m[:, 1] = -m[:, 0]  # right moves back what left moved
    root = write_trajectories(tmp_path / "grid", {"test": _world([acts], m)}, source="toy")
    t = delta.evaluate(Perfect(m), TrajectoryDataset(root, "test"), horizon=4, algebra=MINIGRID, context_frames=1,
                       progress=False)
    assert t["n_clips"] == 2
    # true changes: clip 0: v, v+u, u, u+v (all moved); clip 1: -v, 0, 0, -v (two still, left out)
    assert t["arc_pairs"] == 6 and t["arc_pairs_excluded"] == 2
    # clip 0: forward at step 2 has no inverse, so steps 2..4 leave ARC_inv; clip 1 is invertible
    assert t["arc_inv_steps_excluded"] == 3
    assert t["arc_inv_pairs"] == 1 + 2
    assert t["ARC_ref"] == pytest.approx(1.0) and t["ARC_inv"] == pytest.approx(1.0)


def test_predictor_errors(tmp_path):
    ds, _, m = _continuous_world(tmp_path, n_episodes=1, steps=4)
    with pytest.raises(ValueError, match="needs algebra="):
        delta.evaluate(Perfect(m), ds, horizon=2, progress=False)
    with pytest.raises(ValueError, match=r"predictor returned \(2, 1, 3, 12, 12\), expected frames \(2, 2, 3, 12, 12\)"):
        delta.evaluate(lambda c, a, **_: c, ds, horizon=2, algebra=METAWORLD, context_frames=1, progress=False)
    with pytest.raises(ValueError, match="not one-hot over 4 actions"):  # continuous data, discrete algebra
        delta.evaluate(Perfect(m), ds, horizon=2, algebra=MINIGRID, context_frames=1, progress=False)
    with pytest.raises(ValueError, match="takes 5-D actions .continuous.; .* has 4-D actions"):
        delta.evaluate(Perfect(m), ds, horizon=2, algebra="robonet", context_frames=1, progress=False)


def test_action_sensitivity_against_direct_cross_entropies(tmp_path):
    import torch.nn.functional as F

    from coco_rl.evaluation.action_use import action_sensitivity
    from coco_rl.models import CoCoWorldModel, WorldModelConfig

    g = torch.Generator().manual_seed(0)
    trajs = [make_trajectory(torch.randint(0, 255, (7, 3, 64, 64), dtype=torch.uint8, generator=g),
                             torch.rand(6, 4, generator=g) * 2 - 1, torch.rand(6, generator=g))
             for _ in range(2)]
    ds = TrajectoryDataset(write_trajectories(tmp_path / "d", {"test": trajs}, source="toy"), "test")
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1)).eval()
    # the continuous action pathway starts at zero: the untrained model is exactly action-blind
    blind = action_sensitivity(model, ds, max_transitions=0, batch=5)
    assert blind["transitions"] == 12
    ce = {k: v["all"] for k, v in blind["ce"].items()}
    assert ce["true"] == pytest.approx(ce["shuffled"], rel=1e-6) == pytest.approx(ce["inverse"], rel=1e-6)
    torch.nn.init.normal_(model.transformer.action_emb.weight, std=1.0)
    out = action_sensitivity(model, ds, max_transitions=0, batch=5)
    # independently: one batch of all transitions, the true and the negated actions
    cur, nxt = model.encode(ds.data["pixels"]), model.encode(ds.data["next", "pixels"])
    moved = cur != nxt
    # MetaWorld's inverse negates the hand's x, y, z and keeps the gripper command
    inverse = ds.data["action"] * torch.tensor([-1.0, -1.0, -1.0, 1.0])
    for name, act in (("true", ds.data["action"]), ("inverse", inverse)):
        with torch.no_grad():
            pred = model.predict(cur[:, None], act[:, None].float(), nxt[:, None])
        want = F.cross_entropy(pred["logits"][:, 0].flatten(0, 1), nxt.flatten(), reduction="none").view(nxt.shape)
        assert out["ce"][name]["all"] == pytest.approx(float(want.mean()), rel=1e-5)
        assert out["ce"][name]["changed"] == pytest.approx(float(want[moved].mean()), rel=1e-5)
        if name == "true":
            r = ds.data["next", "reward"]
            assert out["reward_mse"] == pytest.approx(float(((pred["reward"][:, 0] - r) ** 2).mean()), rel=1e-5)
            assert out["reward_var"] == pytest.approx(float(r.var(unbiased=False)), rel=1e-5)
    assert out["changed_share"] == pytest.approx(float(moved.float().mean()))
    assert out["ce"]["shuffled"]["all"] != pytest.approx(out["ce"]["true"]["all"], rel=1e-4)


def test_action_sensitivity_with_two_context_frames(tmp_path):
    import torch.nn.functional as F

    from coco_rl.evaluation.action_use import action_sensitivity
    from coco_rl.models import CoCoWorldModel, WorldModelConfig

    g = torch.Generator().manual_seed(3)
    frames = [torch.randint(0, 255, (5, 3, 64, 64), dtype=torch.uint8, generator=g) for _ in range(2)]
    trajs = [make_trajectory(f, torch.rand(4, 4, generator=g) * 2 - 1) for f in frames]
    ds = TrajectoryDataset(write_trajectories(tmp_path / "d", {"test": trajs}, source="toy"), "test")
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", context_frames=2, horizon=1)).eval()
    torch.nn.init.normal_(model.transformer.action_emb.weight, std=1.0)
    out = action_sensitivity(model, ds, max_transitions=0, batch=4)
    # by hand: steps 1..3 of each 4-step episode, context (s_{t-1}, s_t), target s_{t+1}
    assert out["transitions"] == 6
    ces = []
    for f, traj in zip(frames, trajs):
        for t in range(1, 4):
            z = model.encode(f[t - 1 : t + 2])  # (3, N)
            with torch.no_grad():
                pred = model.predict(z[None, :2], traj["action"][t][None, None].float(), z[None, 2:])
            ces.append(F.cross_entropy(pred["logits"][0, 0], z[2], reduction="none"))
    assert out["ce"]["true"]["all"] == pytest.approx(float(torch.cat(ces).mean()), rel=1e-5)
    with pytest.raises(ValueError, match="3 context frames"):
        action_sensitivity(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", context_frames=3,
                                                                  horizon=1)), TrajectoryDataset(
            write_trajectories(tmp_path / "e", {"test": [make_trajectory(frames[0][:3], torch.zeros(2, 4))]},
                               source="toy"), "test"))

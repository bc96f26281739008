import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from coco_rl.actions import MINIGRID, ContinuousActionAlgebra
from coco_rl.envs import MiniGridPixelEnv
from coco_rl.transforms import InverseAction, MirrorAction, ZeroAction

PENDULUM = ContinuousActionAlgebra(dim=1, inverse_negate=(0,), mirror_negate=(0,), zero_dims=(0,), low=-2.0, high=2.0)


def scripted_actions(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return F.one_hot(torch.randint(0, 4, (n,), generator=g), 4)


def replay(env, actions, seed=0):
    """Step ``env`` through ``actions`` from a seeded reset; return the rollout."""
    env.set_seed(seed)
    td = env.reset()
    out = []
    for a in actions:
        td["action"] = a
        td = env.step(td)
        out.append(td.clone())
        td = step_mdp(td)
        if td["done"].any():
            break
    return torch.stack(out)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ZeroAction(MINIGRID),
        lambda: InverseAction(MINIGRID),
        lambda: MirrorAction(MINIGRID),
        lambda: Compose(MirrorAction(MINIGRID), InverseAction(MINIGRID), ZeroAction(MINIGRID)),
    ],
)
def test_check_env_specs_minigrid(make):
    env = TransformedEnv(MiniGridPixelEnv(), make())
    check_env_specs(env, seed=0)
    rollout = env.rollout(8, break_when_any_done=False)
    assert rollout["pixels"].shape == (8, 3, 64, 64)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ZeroAction(PENDULUM),
        lambda: InverseAction(PENDULUM),
        lambda: MirrorAction(PENDULUM, pixel_keys=()),
        lambda: Compose(InverseAction(PENDULUM), MirrorAction(PENDULUM, pixel_keys=())),
    ],
)
def test_check_env_specs_continuous_gym(make):
    env = TransformedEnv(GymEnv("Pendulum-v1"), make())
    check_env_specs(env, seed=0)


def test_zero_action_env_receives_noop_and_rollout_keeps_policy_action():
    actions = scripted_actions(20)
    out = replay(TransformedEnv(MiniGridPixelEnv(), ZeroAction(MINIGRID)), actions)
    assert torch.equal(out["action"], actions[: len(out)])  # recorded: the policy's action
    assert (out["next", "pixels"] == out["pixels"][:1]).all()  # received: noop, scene still


def test_inverse_action_env_receives_inverse():
    actions = F.one_hot(torch.tensor([0, 0, 1, 2, 1, 2, 0, 3]), 4)
    out = replay(TransformedEnv(MiniGridPixelEnv(), InverseAction(MINIGRID)), actions)
    inv, valid = MINIGRID.inverse_action(actions)
    ref = replay(MiniGridPixelEnv(), inv)
    assert torch.equal(out["next", "pixels"], ref["next", "pixels"])
    assert torch.equal(out["action"], actions)
    assert torch.equal(out["next", "inverse_valid"].squeeze(-1), valid)


def test_inverse_action_on_invalid_modes():
    fwd = F.one_hot(torch.tensor([2]), 4)
    keep = InverseAction(MINIGRID, on_invalid="keep")(TensorDict(action=fwd, batch_size=[1]))
    assert torch.equal(keep["action"], fwd) and not keep["inverse_valid"].any()
    with pytest.raises(ValueError, match="no inverse"):
        InverseAction(MINIGRID, on_invalid="raise")(TensorDict(action=fwd, batch_size=[1]))
    with pytest.raises(ValueError, match="on_invalid"):
        InverseAction(MINIGRID, on_invalid="skip")


def test_mirror_action_env_is_the_mirrored_world():
    actions = scripted_actions(25, seed=3)
    out = replay(TransformedEnv(MiniGridPixelEnv(), MirrorAction(MINIGRID)), actions)
    ref = replay(MiniGridPixelEnv(), MINIGRID.mirror_action(actions))
    assert torch.equal(out["pixels"], ref["pixels"].flip(-1))  # reset frame flipped too
    assert torch.equal(out["next", "pixels"], ref["next", "pixels"].flip(-1))
    assert torch.equal(out["action"], actions[: len(out)])


def test_transforms_on_replay_batch(ssmb_train):
    rb = ssmb_train.replay_buffer(batch_size=6, slice_len=3)
    batch = rb.sample()
    mirrored = MirrorAction(MINIGRID)(batch.clone())
    assert torch.equal(mirrored["pixels"], batch["pixels"].flip(-1))
    assert torch.equal(mirrored["next", "pixels"], batch["next", "pixels"].flip(-1))
    assert torch.equal(mirrored["action"], batch["action"][..., HAND_MIRROR])
    inv = InverseAction(MINIGRID, reverse_time=True)(batch.clone())
    expect, valid = MINIGRID.inverse_action(batch["action"])
    assert torch.equal(inv["action"], expect.flip(1)) and torch.equal(inv["inverse_valid"], valid.flip(1))
    zero = ZeroAction(MINIGRID)(batch.clone())
    assert (zero["action"].argmax(-1) == MINIGRID.zero).all()


# the mirror's action map written out by hand: (left, right, forward, noop) -> (right, left, forward, noop)
HAND_MIRROR = [1, 0, 2, 3]


def test_transform_appended_to_replay_buffer(ssmb_train):
    rb = ssmb_train.replay_buffer(batch_size=16, slice_len=2)
    rb.append_transform(MirrorAction(MINIGRID))
    plain = ssmb_train.replay_buffer(batch_size=16, slice_len=2)
    torch.manual_seed(3)
    batch = rb.sample()
    torch.manual_seed(3)  # the same slices, without the transform
    original = plain.sample()
    assert batch["pixels"].shape == (16, 2, 3, 64, 64)
    assert not torch.equal(original["pixels"], original["pixels"].flip(-1))  # a flip is visible
    turns = original["action"].argmax(-1)
    assert ((turns == 0) | (turns == 1)).any()  # left <-> right is exercised
    assert torch.equal(batch["pixels"], torch.flip(original["pixels"], dims=[-1]))
    assert torch.equal(batch["next", "pixels"], torch.flip(original["next", "pixels"], dims=[-1]))
    assert torch.equal(batch["action"], original["action"][..., HAND_MIRROR])


def test_mirrored_dataset_frames_match_mirrored_branches(ssmb_train):
    """Mirror of the branch under a equals the branch under mirror(a) of the mirrored state."""
    from coco_rl.envs import mirror_state, next_state, render_state
    from coco_rl.envs.minigrid import MiniGridState

    batch = ssmb_train.branch_batch(torch.arange(50))
    for i in range(50):
        s = MiniGridState(batch["state", "layout"][i].numpy(), tuple(batch["state", "agent_pos"][i].tolist()),
                          int(batch["state", "agent_dir"][i]))
        for a in range(4):
            flipped = batch["branches", "pixels"][i, a].flip(-1)
            expected = render_state(next_state(mirror_state(s), MINIGRID.mirror[a])).transpose(2, 0, 1)
            assert torch.equal(flipped, torch.from_numpy(expected.copy()))


def test_errors_missing_key_and_out_of_spec():
    with pytest.raises(KeyError, match="'act' not found"):
        ZeroAction(MINIGRID, action_key="act")(TensorDict(action=scripted_actions(2), batch_size=[2]))
    with pytest.raises(KeyError, match="pixels"):
        MirrorAction(MINIGRID)(TensorDict(action=scripted_actions(2), batch_size=[2]))
    with pytest.raises(ValueError, match="not one-hot"):
        InverseAction(MINIGRID)(TensorDict(action=torch.ones(2, 4, dtype=torch.long), batch_size=[2]))
    env = TransformedEnv(GymEnv("Pendulum-v1"), InverseAction(PENDULUM))
    td = env.reset()
    td["action"] = torch.tensor([5.0])
    with pytest.raises(ValueError, match="upper bound"):
        env.step(td)
    loose = ContinuousActionAlgebra(dim=1, inverse_negate=(0,), mirror_negate=(0,), zero_dims=(0,))
    env = TransformedEnv(GymEnv("Pendulum-v1"), ZeroAction(loose))
    td = env.reset()
    td["action"] = torch.tensor([5.0])
    with pytest.raises(ValueError, match="outside the action spec"):
        env.step(td)
    env = TransformedEnv(MiniGridPixelEnv(), MirrorAction(MINIGRID))
    td = env.reset()
    td["action"] = torch.tensor([0, 0, 0, 0])
    with pytest.raises(ValueError, match="not one-hot"):
        env.step(td)

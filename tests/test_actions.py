import pytest
import torch
import torch.nn.functional as F

from coco_rl.actions import (
    BAIR,
    METAWORLD,
    MINIGRID,
    ROBONET,
    ContinuousActionAlgebra,
    DiscreteActionAlgebra,
    get_algebra,
    inverse_action,
    inverse_sequence,
    mirror_action,
    zero_action,
)

L, R, FWD, NOOP = 0, 1, 2, 3


def onehot(idx):
    return F.one_hot(torch.as_tensor(idx), 4)


def test_minigrid_tables():
    assert MINIGRID.names == ("left", "right", "forward", "noop")
    assert MINIGRID.evaluated == (L, R, FWD)
    inv, valid = inverse_action(onehot([L, R, FWD, NOOP]), MINIGRID)
    assert inv.argmax(-1).tolist() == [R, L, NOOP, NOOP]
    assert valid.tolist() == [True, True, False, True]
    assert mirror_action(onehot([L, R, FWD, NOOP]), MINIGRID).argmax(-1).tolist() == [R, L, FWD, NOOP]
    assert zero_action(onehot([L, R, FWD]), MINIGRID).argmax(-1).tolist() == [NOOP] * 3


def test_index_and_onehot_forms_agree():
    idx = torch.randint(0, 4, (5, 7))
    for fn in (MINIGRID.zero_action, MINIGRID.mirror_action):
        assert torch.equal(fn(onehot(idx)).argmax(-1), fn(idx, "index"))
    inv_oh, valid_oh = MINIGRID.inverse_action(onehot(idx))
    inv_ix, valid_ix = MINIGRID.inverse_action(idx, "index")
    assert torch.equal(inv_oh.argmax(-1), inv_ix) and torch.equal(valid_oh, valid_ix)
    # dtype and one-hot structure are preserved
    out = MINIGRID.mirror_action(onehot(idx).bool())
    assert out.dtype == torch.bool and torch.equal(out.sum(-1), torch.ones(5, 7, dtype=torch.long))


def test_mirror_is_involution_and_inverse_undoes():
    idx = torch.arange(4)
    assert torch.equal(MINIGRID.mirror_action(MINIGRID.mirror_action(idx, "index"), "index"), idx)
    inv, valid = MINIGRID.inverse_action(idx, "index")
    back, _ = MINIGRID.inverse_action(inv, "index")
    assert torch.equal(back[valid], idx[valid])


def test_inverse_sequence_reverses_order():
    seq = onehot([[L, L, FWD, R], [R, R, L, NOOP]])  # (2, 4, 4)
    inv, valid = inverse_sequence(seq, MINIGRID)
    assert inv.argmax(-1).tolist() == [[L, NOOP, R, R], [NOOP, R, L, L]]
    assert valid.tolist() == [[True, False, True, True], [True, True, True, True]]
    assert valid.all(-1).tolist() == [False, True]
    inv_i, valid_i = inverse_sequence(seq.argmax(-1), MINIGRID, form="index")
    assert torch.equal(inv_i, inv.argmax(-1)) and torch.equal(valid_i, valid)
    # explicit time dim: time first
    inv_t, valid_t = inverse_sequence(seq.transpose(0, 1), MINIGRID, time_dim=0)
    assert torch.equal(inv_t.transpose(0, 1), inv) and torch.equal(valid_t.transpose(0, 1), valid)


@pytest.mark.parametrize("algebra", [BAIR, ROBONET, METAWORLD])
def test_continuous_presets(algebra):
    a = torch.rand(3, 5, algebra.dim) * 2 - 1
    inv, valid = algebra.inverse_action(a)
    assert valid.all() and valid.shape == (3, 5)
    for d in range(algebra.dim):
        sign_inv = -1 if d in algebra.inverse_negate else 1
        sign_mir = -1 if d in algebra.mirror_negate else 1
        source = {x: y for pair in algebra.mirror_swap for x, y in (pair, pair[::-1])}.get(d, d)
        assert torch.equal(inv[..., d], sign_inv * a[..., d])
        assert torch.equal(algebra.mirror_action(a)[..., d], sign_mir * a[..., source])
        expected_zero = torch.zeros_like(a[..., d]) if d in algebra.zero_dims else a[..., d]
        assert torch.equal(algebra.zero_action(a)[..., d], expected_zero)
    assert torch.equal(algebra.mirror_action(algebra.mirror_action(a)), a)  # an involution
    # the gripper (last dim) is never negated by the inverse
    assert algebra.dim - 1 not in algebra.inverse_negate
    seq_inv, _ = inverse_sequence(a, algebra)
    assert torch.equal(seq_inv, inv.flip(-2))


def test_continuous_validation():
    METAWORLD.validate(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="last dim 4"):
        METAWORLD.validate(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="upper bound"):
        METAWORLD.validate(torch.full((4,), 1.5))
    with pytest.raises(ValueError, match="floating point"):
        METAWORLD.validate(torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="NaN"):
        BAIR.validate(torch.tensor([float("nan"), 0, 0, 0]))


def test_discrete_validation():
    MINIGRID.validate(onehot([0, 3]))
    with pytest.raises(ValueError, match="last dim 4"):
        MINIGRID.validate(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="not one-hot"):
        MINIGRID.validate(torch.tensor([[1, 1, 0, 0]]))
    with pytest.raises(ValueError, match="out of range"):
        MINIGRID.validate(torch.tensor([4]), "index")
    with pytest.raises(ValueError, match="integers"):
        MINIGRID.validate(torch.tensor([1.0]), "index")


def test_bad_algebra_definitions():
    with pytest.raises(ValueError, match="involution"):
        DiscreteActionAlgebra(names=("a", "b", "c"), zero=0, inverse=(0, 1, 2), mirror=(1, 2, 0))
    with pytest.raises(ValueError, match="one entry per action"):
        DiscreteActionAlgebra(names=("a", "b"), zero=0, inverse=(0,), mirror=(0, 1))
    with pytest.raises(ValueError, match="outside"):
        ContinuousActionAlgebra(dim=2, inverse_negate=(2,), mirror_negate=(), zero_dims=())


def test_get_algebra():
    assert get_algebra("MiniGrid") is MINIGRID
    with pytest.raises(KeyError, match="presets are"):
        get_algebra("atari")


def test_metaworld_mirror_swaps_planar_displacement():
    from coco_rl.actions import ContinuousActionAlgebra

    a = torch.tensor([[0.1, -0.7, 0.3, 0.9]])
    assert torch.allclose(METAWORLD.mirror_action(a), torch.tensor([[-0.7, 0.1, 0.3, 0.9]]))
    with pytest.raises(ValueError, match="negated together"):
        ContinuousActionAlgebra(dim=3, inverse_negate=(), mirror_negate=(0,), zero_dims=(), mirror_swap=((0, 1),))
    with pytest.raises(ValueError, match="disjoint pairs"):
        ContinuousActionAlgebra(dim=3, inverse_negate=(), mirror_negate=(), zero_dims=(), mirror_swap=((0, 1), (1, 2)))

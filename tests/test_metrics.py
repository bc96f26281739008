import math

import pytest
import torch

from coco_rl.metrics import arc_branch, arc_delta, drift_energy, evaluate_controllability
from coco_rl.metrics.reference import SimulatorPredictor, action_blind_predictor, copy_predictor


def rand_frames(*shape, seed=0):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


def test_arc_branch_constructed():
    branches = rand_frames(4, 3, 3, 8, 8)
    perfect = arc_branch(branches, branches, [1, 0, -1], names=["l", "r", "f"])
    assert perfect["arc_ref"] == 1.0 and perfect["arc_inv"] == 1.0
    assert perfect["n_ref"] == 12 and perfect["n_inv"] == 8 and perfect["n_excluded_ref"] == 0
    # a model that always predicts branch 0's frame: only action 0 is right
    blind = branches[:, :1].expand(-1, 3, -1, -1, -1)
    out = arc_branch(blind, branches, [1, 0, -1], names=["l", "r", "f"])
    assert out["arc_ref"] == pytest.approx(1 / 3)
    assert out["arc_per_action"] == {"l": 1.0, "r": 0.0, "f": 0.0}
    # arc_inv judges the prediction under I(a) against branch I(a): I(l)=r (wrong), I(r)=l (right)
    assert out["arc_inv"] == pytest.approx(0.5)
    # swapped predictions: every prediction lands on the other action's branch
    swapped = branches[:, [1, 0, 2]]
    out = arc_branch(swapped, branches, [1, 0, -1])
    assert out["arc_per_action"] == {"0": 0.0, "1": 0.0, "2": 1.0}


def test_arc_branch_excludes_ambiguous_states():
    branches = rand_frames(3, 3, 3, 4, 4)
    branches[0, 1] = branches[0, 0]  # state 0: left and right coincide
    out = arc_branch(branches, branches, [1, 0, -1])
    assert out["n_excluded_ref"] == 2 and out["n_ref"] == 7
    assert out["n_excluded_inv"] == 2 and out["n_inv"] == 4
    assert out["arc_ref"] == 1.0


def test_arc_branch_uint8_equals_float():
    b8 = torch.randint(0, 256, (6, 3, 3, 8, 8), dtype=torch.uint8)
    p8 = torch.randint(0, 256, (6, 3, 3, 8, 8), dtype=torch.uint8)
    a = arc_branch(p8, b8, [1, 0, -1])
    b = arc_branch(p8.double() / 255, b8.double() / 255, [1, 0, -1])
    assert a["arc_per_action"] == b["arc_per_action"]


def test_arc_branch_bad_input():
    x = rand_frames(2, 3, 3, 4, 4)
    with pytest.raises(ValueError, match=r"\[N, B, C, H, W\]"):
        arc_branch(x, x[:, :2], [1, 0, -1])
    with pytest.raises(ValueError, match="5 dims"):
        arc_branch(x[0], x[0], [1, 0, -1])
    with pytest.raises(ValueError, match="inverse must hold 3"):
        arc_branch(x, x, [1, 0])
    with pytest.raises(ValueError, match="uint8 or floating"):
        arc_branch(x.long(), x.long(), [1, 0, -1])


def test_arc_delta_constructed():
    cur = rand_frames(5, 3, 8, 8)
    delta = rand_frames(5, 2, 3, 8, 8, seed=1) - 0.5
    target = cur[:, None] + delta
    good = arc_delta(cur, target, pred_ref=target, pred_inv=cur[:, None] - 0.3 * delta)
    assert good["arc_ref"] == pytest.approx(1.0) and good["arc_inv"] == pytest.approx(1.0)
    assert good["n"] == 10 and good["n_excluded"] == 0
    # an action-blind model predicts the same change under the inverse: ARC_inv = -ARC_ref
    blind = arc_delta(cur, target, pred_ref=cur[:, None] + 0.5 * delta, pred_inv=cur[:, None] + 0.5 * delta)
    assert blind["arc_inv"] == pytest.approx(-blind["arc_ref"])
    # no predicted change has no direction: cosine 0
    still = arc_delta(cur, target, cur[:, None].expand_as(target), cur[:, None].expand_as(target))
    assert still["arc_ref"] == 0.0
    # samples without true change are excluded and counted
    target[0, 1] = cur[0]
    out = arc_delta(cur, target, target, target)
    assert out["n_excluded"] == 1 and out["n"] == 9


def test_drift_energy_known_values():
    cur = torch.zeros(2, 1, 2, 2)
    target = torch.ones(2, 3, 1, 2, 2)  # true change energy 4 per frame
    pred = torch.full((2, 1, 1, 2, 2), 0.5)  # zero-action drift energy 1 per frame
    out = drift_energy(cur, pred, target)
    assert out["de"] == pytest.approx(0.25) and out["de_mse"] == pytest.approx(0.25)
    assert out["energy_zero"] == pytest.approx(1.0) and out["energy_true"] == pytest.approx(4.0)
    assert drift_energy(cur, cur[:, None], target)["de"] == 0.0
    assert math.isnan(drift_energy(cur, pred, cur[:, None])["de"])
    with pytest.raises(ValueError, match="does not match current"):
        drift_energy(cur, pred[:, :, :, :1], target)


def test_reference_simulator(ssmb_test):
    t = evaluate_controllability(SimulatorPredictor(), ssmb_test, batch_size=128, progress=False)
    assert t["ARC_ref"] == 1.0 and t["ARC_inv"] == 1.0
    assert t["ARC_motion"] == 1.0 and t["ARC_rotation"] == 1.0
    assert t["DE"] == 0.0 and t["DE_mse"] == 0.0
    assert t["n_states"] == len(ssmb_test) and t["n_excluded_ref"] == 0


def test_reference_copy(ssmb_test):
    t = evaluate_controllability(copy_predictor, ssmb_test, batch_size=128, progress=False)
    blocked = ssmb_test.data["blocked"].double().mean().item()
    assert t["DE"] == 0.0 and t["DE_mse"] == 0.0
    # copying is right for forward exactly where forward is blocked (s^forward == s_t)
    assert t["ARC_motion"] == pytest.approx(blocked)
    # and the frame sits exactly as far from the left as from the right turn: one right per state
    assert t["ARC_ref"] == pytest.approx(1 / 3)


def test_reference_action_blind(ssmb_test):
    t = evaluate_controllability(action_blind_predictor, ssmb_test, batch_size=100, progress=False)
    assert t["ARC_ref"] == pytest.approx(1 / 3)  # right only for the factual action
    d = ssmb_test.data
    cur = d["pixels"].double() / 255
    num = (d["next", "pixels"].double() / 255 - cur).pow(2).flatten(1).sum(-1).mean()
    den = (d["branches", "pixels"][:, :3].double() / 255 - cur[:, None]).pow(2).flatten(2).sum(-1).mean()
    assert t["DE"] == pytest.approx(float(num / den))
    assert t["DE"] > 0.5


def test_evaluate_rejects_bad_predictor(ssmb_test):
    with pytest.raises(ValueError, match="predictor returned shape"):
        evaluate_controllability(lambda ctx, a: ctx["pixels"][:, None, :, :32], ssmb_test, progress=False)


def test_psnr_ssim_known_values():
    from coco_rl.metrics.video import psnr, ssim

    x = torch.full((2, 3, 16, 16), 0.5)
    assert torch.allclose(psnr(x, x + 0.1), torch.full((2,), 20.0, dtype=torch.float64))  # MSE 0.01
    assert torch.allclose(ssim(x, x), torch.ones(2, dtype=torch.float64))
    # constant frames a, b: SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.5, 0.3, 0.01**2
    assert float(ssim(x, torch.full_like(x, b))[0]) == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1))
    u8 = (x * 255).round().to(torch.uint8)
    assert torch.allclose(psnr(u8, u8), torch.full((2,), 100.0, dtype=torch.float64))
    with pytest.raises(ValueError, match="same shape"):
        psnr(x, x[..., :8])
    with pytest.raises(ValueError, match="smaller than"):
        ssim(x[..., :8, :8], x[..., :8, :8])

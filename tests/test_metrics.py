import math

import pytest
import torch

from coco_rl.metrics import arc_branch, arc_branch_sums, arc_delta, drift_energy, evaluate_controllability
from coco_rl.evaluation.references import SimulatorPredictor, action_blind_predictor, copy_predictor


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


def _pixels(*rows):
    """Frames ``[1, K, 1, 1, 2]`` (or ``[1, 1, 1, 2]`` for one row) from 2-pixel rows."""
    t = torch.tensor(rows, dtype=torch.float64)
    return t.view(1, 1, 1, 2) if t.ndim == 1 else t.view(1, len(rows), 1, 1, 2)


def test_arc_delta_hand_computed():
    # s_t = (0, 0); true changes (1, 0) then (0, 1)
    cur, target = _pixels(0, 0), _pixels([1, 0], [0, 1])
    ref = _pixels([1, 1], [0, 1])  # cos 1/sqrt(2), then 1
    inv = _pixels([-1, 0], [1, 1])  # -Δinv = (1, 0): cos 1; (-1, -1) against (0, 1): cos -1/sqrt(2)
    r = 1 / math.sqrt(2)
    out = arc_delta(cur, target, ref, inv)
    assert out["arc_ref"] == pytest.approx((r + 1) / 2) and out["arc_inv"] == pytest.approx((1 - r) / 2)
    assert out["n"] == out["n_inv"] == 2 and out["n_inv_undefined"] == 0
    # an action-blind model predicts the same under the inverse: (-(r + 1) / 2 by hand)
    assert arc_delta(cur, target, ref, ref)["arc_inv"] == pytest.approx(-(r + 1) / 2)
    # step 2's inverse undefined: ARC_inv from step 1 only, ARC_ref untouched
    out = arc_delta(cur, target, ref, inv, inv_valid=torch.tensor([[True, False]]))
    assert out["arc_inv"] == pytest.approx(1.0) and out["arc_ref"] == pytest.approx((r + 1) / 2)
    assert out["n"] == 2 and out["n_inv"] == 1 and out["n_inv_undefined"] == 1
    # no predicted change has no direction: cosine 0
    still = arc_delta(cur, target, cur[:, None].expand_as(target), cur[:, None].expand_as(target))
    assert still["arc_ref"] == 0.0
    # samples without true change are excluded and counted
    target[0, 1] = cur[0]
    out = arc_delta(cur, target, ref, inv)
    assert out["n_excluded"] == 1 and out["n"] == 1 and out["arc_ref"] == pytest.approx(r)
    with pytest.raises(ValueError, match=r"inv_valid must be bool \(1, 2\)"):
        arc_delta(cur, target, ref, inv, inv_valid=torch.ones(2, 1, dtype=torch.bool))


def test_arc_branch_ties_count_one_over_n():
    # one state, three branches of two uint8 pixels: exact integer L1 distances
    branches = torch.tensor([[0, 0], [2, 0], [0, 2]], dtype=torch.uint8).view(1, 3, 1, 1, 2)
    preds = torch.tensor([[1, 0],  # under a0: 1 from b0 and b1, 3 from b2 -> tie of 2, credit 1/2
                          [1, 1],  # under a1: 2 from every branch -> tie of 3, credit 1/3
                          [0, 2]],  # under a2: on b2 -> 1
                         dtype=torch.uint8).view(1, 3, 1, 1, 2)
    out = arc_branch(preds, branches, [1, 0, -1], names=["l", "r", "f"])
    assert out["arc_per_action"] == pytest.approx({"l": 1 / 2, "r": 1 / 3, "f": 1.0})
    assert out["arc_ref"] == pytest.approx((1 / 2 + 1 / 3 + 1) / 3)
    assert out["arc_inv"] == pytest.approx((1 / 2 + 1 / 3) / 2)  # over l and r, which have inverses
    # the same frames in [0, 1] floats: 1/255 steps are not exact, so check a tie that is
    f = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]]).view(1, 3, 1, 1, 2)
    p = torch.tensor([[0.25, 0.0], [0.25, 0.25], [0.0, 0.5]]).view(1, 3, 1, 1, 2)
    assert arc_branch(p, f, [1, 0, -1])["arc_per_action"] == pytest.approx({"0": 1 / 2, "1": 1 / 3, "2": 1.0})


def test_metric_tensors_follow_the_input_device():
    # with meta as the default device, any tensor built without the input's device lands on
    # meta and cannot meet the CPU inputs: the functions must build everything on the input's device
    b8 = torch.randint(0, 256, (4, 3, 3, 8, 8), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    cur = b8[:, 0]
    with torch.device("meta"):
        sums = arc_branch_sums(b8, b8, [1, 0, -1])
        assert all(v.device.type == "cpu" for v in sums.values())
        assert arc_branch(b8, b8, [1, 0, -1])["arc_ref"] == 1.0
        assert drift_energy(cur, cur[:, None], b8)["de"] == 0.0
        assert arc_delta(cur, b8, b8, b8, inv_valid=torch.ones(4, 3, dtype=torch.bool, device="cpu"))["arc_ref"] == pytest.approx(1.0)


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
    # elsewhere the frame sits exactly as far from the left as from the right turn, nearer than
    # the forward frame: a tie of two, worth 1/2 to each turn (not 1 to "left", the lower index)
    per = t["ARC_per_action"]
    assert per["left"] == pytest.approx((1 - blocked) / 2) and per["right"] == pytest.approx((1 - blocked) / 2)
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


def test_model_predictor_never_sees_the_outcome(ssmb_test):
    seen = []

    def model_like(context, actions):
        keys = set(context.keys(include_nested=True))
        assert not {"next", ("next", "pixels"), "state", "blocked", "branches"} & keys, keys
        seen.append(keys)
        return context["pixels"][:, None]

    t = evaluate_controllability(model_like, ssmb_test, batch_size=200, progress=False)
    assert seen and {"pixels", ("context", "pixels"), "action"} <= seen[0]
    assert t["DE"] == 0.0  # it ran to the end: the copy's answer
    # the privileged references still read them (the action-blind one returns next pixels)
    assert action_blind_predictor.privileged and SimulatorPredictor.privileged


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

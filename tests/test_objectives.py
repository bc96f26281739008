import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from coco_rl.models import CoCoWorldModel, WorldModelConfig
from coco_rl.objectives import ASC2Loss, CoCoLoss, MSC2Loss, PredictionLoss, TokenizerLoss, make_loss

L, R, FWD, NOOP = 0, 1, 2, 3


def model(algebra="minigrid", **kw):
    torch.manual_seed(0)
    return CoCoWorldModel(WorldModelConfig.preset("tiny", algebra=algebra, horizon=3, **kw))


def clip(actions, b=None, seed=0, continuous=False):
    actions = torch.as_tensor(actions)
    if not continuous:
        actions = F.one_hot(actions, 4)
    b, t = actions.shape[:2]
    g = torch.Generator().manual_seed(seed)
    px = torch.randint(0, 256, (b, t + 1, 3, 64, 64), dtype=torch.uint8, generator=g)
    return TensorDict(
        pixels=px[:, :-1],
        action=actions,
        next=TensorDict(
            pixels=px[:, 1:],
            reward=torch.rand(b, t, 1, generator=g),
            terminated=torch.zeros(b, t, 1, dtype=torch.bool),
            batch_size=[b, t],
        ),
        batch_size=[b, t],
    )


def uniform_logits(m):
    torch.nn.init.zeros_(m.transformer.lm_head.weight)  # every token equally likely


def test_known_values_with_uniform_logits():
    m = model()
    uniform_logits(m)
    logv = math.log(m.config.tokenizer.vocab_size)
    out = CoCoLoss(m, horizon=2, lambda_ref=1.0, lambda_cyc=0.5, lambda_zero=2.0, lambda_mir=0.0)(clip([[L, R], [R, R]]))
    assert out["loss_ref"].item() == pytest.approx(logv, rel=1e-5)
    assert out["loss_cyc"].item() == pytest.approx(0.5 * logv, rel=1e-5)
    assert out["loss_zero"].item() == pytest.approx(2.0 * logv, rel=1e-5)
    assert out["cycle_valid_fraction"].item() == 1.0


def test_reference_loss_matches_manual_cross_entropy():
    m = model()
    td = clip([[L, FWD], [R, NOOP]])
    out = PredictionLoss(m, horizon=2)(td.clone())
    frames = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1))
    pred = m.predict(frames[:, :1], td["action"], frames[:, 1:3])
    manual = F.cross_entropy(pred["logits"].flatten(0, 2), frames[:, 1:3].flatten())
    assert out["loss_ref"].item() == pytest.approx(manual.item(), rel=1e-5)
    assert out["loss_reward"].item() == pytest.approx(F.mse_loss(pred["reward"], td["next", "reward"]).item(), rel=1e-5)
    assert set(k for k in out.keys() if k.startswith("loss_")) == {"loss_ref", "loss_reward", "loss_termination"}


def test_zero_branch_targets_current_frame():
    m = model()
    td = clip([[FWD, FWD]])
    out = MSC2Loss(m, horizon=2, lambda_cyc=0.0)(td.clone())
    frames = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1))
    zero = F.one_hot(torch.full((1, 2), NOOP), 4)
    target = frames[:, :1].expand(-1, 2, -1)
    pred = m.predict(frames[:, :1], zero, target)
    manual = F.cross_entropy(pred["logits"].flatten(0, 2), target.flatten())
    assert out["loss_zero"].item() == pytest.approx(manual.item(), rel=1e-5)


def test_cycle_masks_non_invertible_sequences_and_stops_gradient(monkeypatch):
    m = model()
    loss = MSC2Loss(m, horizon=2, lambda_ref=0.0, lambda_zero=0.0)
    out = loss(clip([[FWD, L], [L, FWD]]))  # every sequence holds a forward: no inverse
    assert out["cycle_valid_fraction"].item() == 0.0 and out["loss_cyc"].item() == 0.0
    seen = []
    original = m.transformer.generate

    def spy(*args, **kwargs):
        res = original(*args, **kwargs)
        seen.append((args[0].shape[0], res["tokens"].requires_grad, torch.is_grad_enabled()))
        return res

    monkeypatch.setattr(m.transformer, "generate", spy)
    out = loss(clip([[L, R], [FWD, R], [R, R]]))
    assert out["cycle_valid_fraction"].item() == pytest.approx(2 / 3)
    assert seen == [(2, False, False)]  # only invertible sequences are rolled out, without grad
    m.zero_grad()
    out["loss_cyc"].backward()
    grad = m.transformer.action_emb.weight.grad
    # the inverse branch conditions on I(A): left and right rows get gradient, forward and noop none
    assert grad[L].abs().sum() > 0 and grad[R].abs().sum() > 0
    assert grad[FWD].abs().sum() == 0 and grad[NOOP].abs().sum() == 0


def test_zero_loss_gradient_only_through_zero_action():
    m = model()
    out = MSC2Loss(m, horizon=2, lambda_ref=0.0, lambda_cyc=0.0, lambda_reward=0.0, lambda_termination=0.0)(clip([[L, FWD], [R, L]]))
    m.zero_grad()
    out["loss_zero"].backward()
    grad = m.transformer.action_emb.weight.grad
    assert grad[NOOP].abs().sum() > 0 and grad[:3].abs().sum() == 0
    assert m.transformer.lm_head.weight.grad.abs().sum() > 0


def test_mirror_loss_matches_manual():
    m = model()
    td = clip([[L], [FWD]])
    out = ASC2Loss(m, horizon=1, lambda_mir=0.5)(td.clone())
    frames = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1))
    mframes = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1).flip(-1))
    h = m.predict(frames[:, :1], td["action"], frames[:, 1:2])["hidden"]
    mirrored_actions = F.one_hot(torch.tensor([[R], [FWD]]), 4)
    hm = m.predict(mframes[:, :1], mirrored_actions, mframes[:, 1:2])["hidden"]
    flipped = h.reshape(2, 1, 8, 8, -1).flip(3).reshape(h.shape)
    manual = F.smooth_l1_loss(flipped, hm)
    assert out["loss_mir"].item() == pytest.approx(0.5 * manual.item(), rel=1e-4)
    # precomputed tokens give the same loss
    td2 = td.clone()
    td2["tokens"], td2["next", "tokens"] = frames[:, :1], frames[:, 1:]
    td2["mirror_tokens"], td2["next", "mirror_tokens"] = mframes[:, :1], mframes[:, 1:]
    out2 = ASC2Loss(m, horizon=1, lambda_mir=0.5)(td2.exclude("pixels", ("next", "pixels")))
    assert out2["loss_mir"].item() == pytest.approx(out["loss_mir"].item(), rel=1e-5)


def test_mirror_loss_zero_for_equivariant_hidden_states(monkeypatch):
    """If the mirrored branch's hidden states are the flipped original ones, L_mir is 0."""
    m = model()
    loss = ASC2Loss(m, horizon=1, lambda_mir=1.0)
    original = m.predict

    def equivariant(ctx, act, fut):
        out = original(ctx, act, fut)
        b = ctx.shape[0] // 2
        h = out["hidden"]
        mirrored = h[:b].reshape(b, 1, 8, 8, -1).flip(3).reshape(h[:b].shape)
        out["hidden"] = torch.cat([h[:b], mirrored])
        return out

    monkeypatch.setattr(m, "predict", equivariant)
    assert loss(clip([[L], [R]]))["loss_mir"].item() == 0.0


def test_coco_equals_sum_of_parts():
    m = model()
    td = clip([[L, R], [FWD, L], [R, L]])
    coco = CoCoLoss(m, horizon=2, lambda_mir=0.3)(td.clone())
    msc2 = MSC2Loss(m, horizon=2)(td.clone())
    asc2 = ASC2Loss(m, horizon=2, lambda_mir=0.3)(td.clone())
    for key in ("loss_ref", "loss_cyc", "loss_zero"):
        assert coco[key].item() == pytest.approx(msc2[key].item(), rel=1e-4)
    assert coco["loss_mir"].item() == pytest.approx(asc2["loss_mir"].item(), rel=1e-4)


def test_continuous_actions_and_replay_buffer_batches(ssmb_train):
    m = model("bair")
    td = clip(torch.rand(3, 2, 4) * 2 - 1, continuous=True)
    out = CoCoLoss(m, horizon=2)(td)
    assert out["cycle_valid_fraction"].item() == 1.0  # continuous actions always invert
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    batch = ssmb_train.replay_buffer(batch_size=4, slice_len=2).sample()
    out = CoCoLoss(model(), horizon=2)(batch)
    assert torch.isfinite(torch.stack([v for k, v in out.items() if k.startswith("loss_")])).all()


def test_set_keys_and_errors():
    m = model()
    td = clip([[L]])
    td.rename_key_("action", "act")
    loss = PredictionLoss(m)
    with pytest.raises(KeyError, match="batch has no"):
        loss(td)
    loss.set_keys(action="act")
    assert "loss_ref" in loss(td).keys()
    with pytest.raises(ValueError, match="too short"):
        PredictionLoss(m, horizon=3)(clip([[L]]))
    with pytest.raises(ValueError, match="lambda_mir > 0"):
        ASC2Loss(m, lambda_mir=0)
    with pytest.raises(ValueError, match="unknown loss"):
        make_loss("dreamer", m)
    bad = clip([[L]])
    bad["action"] = torch.ones(1, 1, 4, dtype=torch.long)
    with pytest.raises(ValueError, match="not one-hot"):
        PredictionLoss(m)(bad)


def test_tokenizer_loss_gradients():
    m = model()
    loss = TokenizerLoss(m.tokenizer)
    out = loss(TensorDict(pixels=torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8), batch_size=[2]))
    assert out["loss_tile"] >= out["loss_mse"]  # the worst tiles are at least as bad as the average
    (out["loss_mse"] + out["loss_l1"] + out["loss_tile"]).backward()
    assert m.tokenizer.encoder[0].weight.grad.abs().sum() > 0


def test_cf_fraction_applies_counterfactual_branches_to_a_sub_batch():
    m = model()
    m.eval()  # no dropout: the two calls must see the same network
    td = clip([[L, R], [R, L], [L, L], [R, R], [FWD, L], [L, FWD]], seed=3)
    full = CoCoLoss(m, horizon=2, lambda_mir=0.1)
    half = CoCoLoss(m, horizon=2, lambda_mir=0.1, cf_fraction=0.5)
    out_half, out_sub, out_all = half(td.clone()), full(td[:3].clone()), full(td.clone())
    # counterfactual terms are those of the first ceil(0.5 * 6) = 3 clips ...
    for key in ("loss_zero", "loss_cyc", "loss_mir", "cycle_valid_fraction"):
        assert out_half[key].item() == pytest.approx(out_sub[key].item(), rel=1e-5), key
    # ... while the reference loss still uses the whole batch
    assert out_half["loss_ref"].item() == pytest.approx(out_all["loss_ref"].item(), rel=1e-5)
    assert abs(out_half["loss_zero"].item() - out_all["loss_zero"].item()) > 1e-4  # a different subset
    with pytest.raises(ValueError, match="cf_fraction"):
        CoCoLoss(m, cf_fraction=0.0)


def test_cycle_from_the_true_future_frame(monkeypatch):
    m = model()
    m.eval()
    td = clip([[L], [R], [FWD]], seed=5)

    def no_rollout(*a, **k):
        raise AssertionError("cycle_context='true' must not roll out")

    monkeypatch.setattr(m.transformer, "generate", no_rollout)
    out = MSC2Loss(m, horizon=1, lambda_zero=0.0, cycle_context="true")(td.clone())
    frames = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1))  # (3, 2, N)
    inv = F.one_hot(torch.tensor([[R], [L]]), 4)  # forward (clip 2) has no inverse: masked out
    pred = m.predict(frames[:2, 1:2], inv, frames[:2, 0:1])  # from Z_{t+1} back toward Z_t
    manual = F.cross_entropy(pred["logits"].flatten(0, 2), frames[:2, 0:1].flatten())
    assert out["loss_cyc"].item() == pytest.approx(manual.item(), rel=1e-5)
    assert out["cycle_valid_fraction"].item() == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="cycle_context"):
        CoCoLoss(m, cycle_context="dream")

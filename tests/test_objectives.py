import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from coco_rl.models import CoCoWorldModel, WorldModelConfig
from coco_rl.objectives import ASC2Loss, CoCoLoss, LossConfig, MSC2Loss, PredictionLoss, TokenizerLoss, make_loss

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


def position_only(m, slot_vectors):
    """Hand-set weights: every block is the identity (attention and MLP outputs zeroed) and
    every embedding but the slot's is zero, so the hidden state that predicts token ``j`` is
    ``LayerNorm(slot_vectors[j])`` whatever the frames and actions."""
    tf = m.transformer
    with torch.no_grad():
        for p in (tf.tok_emb.weight, tf.frame_emb.weight, tf.sof_context, tf.sof_future, tf.action_emb.weight):
            p.zero_()
        for block in tf.blocks:
            block.attn.proj.weight.zero_()
            block.mlp[2].weight.zero_()
        tf.slot_emb.weight.copy_(slot_vectors)
    m.eval()
    return m


def layer_norm(x, eps=1e-5):
    """LayerNorm without affine parameters, from its definition."""
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps)


# the constant logits of ``constant_logits``: token v scores ELL[v] (0 for v > 4)
ELL = {1: 1.0, 2: 2.0, 3: 3.0, 4: 4.0}


def constant_logits(m):
    """Every position's logits are the vector ``ELL`` (0 elsewhere): the hidden state is
    ``s (e_0 - e_1)`` everywhere and ``lm_head`` maps ``e_0`` to ``ELL / s``."""
    d, n = m.config.transformer.n_embd, m.config.transformer.frame_len
    u = torch.zeros(d)
    u[0], u[1] = 1.0, -1.0
    position_only(m, u.expand(n, d))
    s = 1.0 / math.sqrt(2.0 / d + 1e-5)  # LayerNorm of e_0 - e_1: mean 0, variance 2 / d
    with torch.no_grad():
        w = m.transformer.lm_head.weight
        w.zero_()
        for v, value in ELL.items():
            w[v, 0] = value / s
    return m


def ce_of(token, vocab):
    """Cross-entropy of ``token`` under the constant logits, by hand: log sum exp - logit."""
    lse = math.log(vocab - len(ELL) + sum(math.exp(x) for x in ELL.values()))
    return lse - ELL.get(token, 0.0)


def token_clip(frame_ids, actions, n):
    """A [B, T] clip of precomputed tokens: frame ``i`` of every row is all ``frame_ids[i]``."""
    actions = F.one_hot(torch.as_tensor(actions), 4)
    b, t = actions.shape[:2]
    frames = torch.as_tensor(frame_ids).view(1, t + 1, 1).expand(b, t + 1, n).clone()
    return TensorDict(tokens=frames[:, :-1], action=actions,
                      next=TensorDict(tokens=frames[:, 1:], batch_size=[b, t]), batch_size=[b, t])


@pytest.mark.parametrize("cycle_target, cyc_frames", [("start", [1]), ("all", [2, 1])])
def test_known_cross_entropies_with_non_uniform_logits(cycle_target, cyc_frames):
    m = constant_logits(model())
    vocab, n = m.config.tokenizer.vocab_size, m.config.tokenizer.tokens_per_frame
    # Z_t = 1, Z_{t+1} = 2, Z_{t+2} = 4: each branch's target frames give a different value
    td = token_clip([1, 2, 4], [[L, R], [R, R]], n)
    loss = CoCoLoss(m, horizon=2, lambda_ref=1.0, lambda_cyc=0.5, lambda_zero=2.0, lambda_mir=0.0,
                    lambda_reward=0.0, lambda_termination=0.0, cycle_target=cycle_target)
    out = loss(td)
    assert out["loss_ref"].item() == pytest.approx((ce_of(2, vocab) + ce_of(4, vocab)) / 2, rel=1e-5)
    assert out["loss_zero"].item() == pytest.approx(2.0 * ce_of(1, vocab), rel=1e-5)
    # "start": only Z_t = 1 (the paper's d(S~_t, S_t)); "all": Z_{t+1} = 2 then Z_t = 1
    expected_cyc = sum(ce_of(z, vocab) for z in cyc_frames) / len(cyc_frames)
    assert out["loss_cyc"].item() == pytest.approx(0.5 * expected_cyc, rel=1e-5)
    assert out["cycle_valid_fraction"].item() == 1.0


def test_cycle_target_default_and_config():
    from coco_rl.training.config import TrainConfig, parse_overrides

    m = model()
    assert CoCoLoss(m).cycle_target == "start" and MSC2Loss(m).cycle_target == "start"
    assert TrainConfig().loss.cycle_target == "start"
    cfg = parse_overrides(["preset=debug", "loss.kind=msc2", "loss.cycle_target=all", "loss.cf_warmup=5"])
    built = make_loss(cfg.loss, m, cfg.horizon)
    assert (type(built).__name__, built.cycle_target, built.cf_warmup, built.lambda_mir) == ("MSC2Loss", "all", 5, 0.0)
    with pytest.raises(ValueError, match="cycle_target must be 'start' or 'all', got 'last'"):
        CoCoLoss(m, cycle_target="last")


def test_counterfactual_ramp_is_applied_by_the_loss():
    m = constant_logits(model())
    vocab, n = m.config.tokenizer.vocab_size, m.config.tokenizer.tokens_per_frame
    td = token_clip([1, 2], [[L], [R]], n)
    loss = CoCoLoss(m, horizon=1, lambda_cyc=0.5, lambda_zero=2.0, lambda_mir=0.0, cf_warmup=4)
    # step s weighs the counterfactual terms (s + 1) / 4, capped at 1
    for step, weight in ((0, 0.25), (1, 0.5), (3, 1.0), (9, 1.0)):
        assert loss.set_step(step) == weight
        out = loss(td.clone())
        assert out["loss_ref"].item() == pytest.approx(ce_of(2, vocab), rel=1e-5)  # never ramped
        assert out["loss_zero"].item() == pytest.approx(weight * 2.0 * ce_of(1, vocab), rel=1e-5)
        assert out["loss_cyc"].item() == pytest.approx(weight * 0.5 * ce_of(1, vocab), rel=1e-5)
        assert out["cf_weight"].item() == weight
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        assert total.item() == pytest.approx(ce_of(2, vocab) + weight * 2.5 * ce_of(1, vocab), rel=1e-5)
    assert CoCoLoss(m).set_step(0) == 1.0  # no ramp by default
    with pytest.raises(ValueError, match="cf_warmup must be >= 0, got -1"):
        CoCoLoss(m, cf_warmup=-1)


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


def test_a_refiner_adds_its_cross_entropy_on_the_masked_slots_of_each_branch_target():
    """With ``refine_layers=1``: ``loss_ref`` is the trunk's cross-entropy plus the refiner's
    mean over the slots it masked (the same mask rebuilt from a second forward pass under
    the same seed); ``loss_zero`` adds the refiner too."""
    from coco_rl.cli import set_options

    torch.manual_seed(0)
    m = CoCoWorldModel(set_options(WorldModelConfig.preset("tiny", horizon=3), {"transformer.refine_layers": 1}))
    td = clip([[L, FWD], [R, NOOP]])
    frames = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1))
    torch.manual_seed(7)
    out = PredictionLoss(m, horizon=2)(td.clone())
    torch.manual_seed(7)
    pred = m.predict(frames[:, :1], td["action"], frames[:, 1:3])
    target = frames[:, 1:3]
    trunk = F.cross_entropy(pred["logits"].flatten(0, 2), target.flatten())
    mask = pred["refine_mask"]
    assert 0 < int(mask.sum()) < mask.numel()
    refined = [F.cross_entropy(pred["refined_logits"][i][mask[i]], target[i][mask[i]]) for i in range(2)]
    expected = trunk + (refined[0] + refined[1]) / 2  # the mean over each sequence's masked slots, then over sequences
    assert out["loss_ref"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert out["ce_refined"].item() == pytest.approx(((refined[0] + refined[1]) / 2).item(), rel=1e-5)
    zero = MSC2Loss(m, horizon=2, lambda_cyc=0.0)(td.clone())
    assert "ce_refined" in zero.keys() and zero["loss_zero"] > 0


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


def _grid_slots(m, cell):
    """Slot vectors ``[N + 1, D]``: token ``j`` (grid row ``r``, column ``w``) gets ``cell(r, w)``."""
    g, d = m.config.tokenizer.grid, m.config.transformer.n_embd
    slots = torch.zeros(m.config.transformer.frame_len, d)
    for j in range(g * g):
        slots[j, :3] = torch.tensor(cell(j // g, j % g), dtype=torch.float32)
    return slots


def _smooth_l1(a, b):
    d = (a - b).abs()
    return torch.where(d < 1, 0.5 * d**2, d - 0.5).mean()


def test_mirror_loss_through_the_forward_of_a_hand_set_transformer():
    """The hidden state at grid cell (r, w) is LayerNorm(cell(r, w)) for the original and the
    mirrored branch alike (position-only weights), so L_mir compares cell(r, g-1-w) with cell(r, w)."""
    g = model().config.tokenizer.grid
    td = clip([[L], [FWD], [R]])
    # symmetric in w: the hidden states are exactly mirror-equivariant, L_mir = 0
    m = model()
    position_only(m, _grid_slots(m, lambda r, w: (abs(w - (g - 1) / 2), 2.0 * r, 1.0)))
    assert ASC2Loss(m, horizon=1, lambda_mir=1.0)(td.clone())["loss_mir"].item() == 0.0
    # asymmetric in w and in r: the hand value of SmoothL1 between the width-flipped grid and the grid
    m = model()
    cell = lambda r, w: (float(w), 2.0 * r, 0.0)  # noqa: E731
    position_only(m, _grid_slots(m, cell))
    grid = layer_norm(torch.stack([torch.stack([_pad(cell(r, w), m) for w in range(g)]) for r in range(g)]))
    expected = _smooth_l1(grid.flip(1), grid).item()  # flip the width axis only
    # clearly non-zero, and not what flipping the height (or the whole token order) would give
    assert expected > 0.01 and abs(expected - _smooth_l1(grid.flip(0), grid).item()) > 0.01
    assert abs(expected - _smooth_l1(grid.flip(0).flip(1), grid).item()) > 0.01
    out = ASC2Loss(m, horizon=1, lambda_mir=0.5, cf_warmup=2)(td.clone())  # step 0: ramp weight 1/2
    assert out["mirror_l1"].item() == pytest.approx(expected, rel=1e-4)
    assert out["loss_mir"].item() == pytest.approx(0.25 * expected, rel=1e-4)


def _pad(values, m):
    x = torch.zeros(m.config.transformer.n_embd)
    x[:3] = torch.tensor(values, dtype=torch.float32)
    return x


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
    with pytest.raises(TypeError, match="make_loss takes a LossConfig"):
        make_loss("coco", m)
    with pytest.raises(ValueError, match="loss.kind='dreamer'"):
        LossConfig(kind="dreamer")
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


PREDICTED = 100  # token id of the model's prediction of the frame at time tau: PREDICTED + tau


@pytest.mark.parametrize("cycle_context", ["rollout", "true"])
@pytest.mark.parametrize("cycle_target", ["start", "all"])
@pytest.mark.parametrize("c", [1, 2, 3])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_inverse_context_never_holds_a_cycle_target(monkeypatch, c, k, cycle_target, cycle_context):
    """Every frame has its own token id (true frame at time tau: tau; the rollout's prediction
    of it: 100 + tau); a spy on the transformer's forward records what the inverse branch is fed."""
    torch.manual_seed(0)
    m = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=3, context_frames=c))
    m.eval()
    n, t = m.config.tokenizer.tokens_per_frame, c - 1  # t: time of the current frame Z_t
    steps = c - 1 + k
    td = token_clip(list(range(c + k)), [([L, R] * 3)[:steps], ([R, R] * 3)[:steps]], n)

    def fake_generate(context, actions, **kw):  # the reference rollout: predictions of t+1..t+K
        assert (context[:, :, 0] == torch.arange(c)).all()  # it starts from the true Z_{<=t}
        tokens = (PREDICTED + t + 1 + torch.arange(k)).view(1, k, 1).expand(context.shape[0], k, n)
        return TensorDict(tokens=tokens.clone(), batch_size=[context.shape[0], k])

    monkeypatch.setattr(m.transformer, "generate", fake_generate)
    # decoding and re-tokenizing the endpoint gives back the prediction of time t + K
    monkeypatch.setattr(m, "decode", lambda tok: torch.zeros(*tok.shape[:-1], 3, 64, 64))
    monkeypatch.setattr(m, "encode", lambda px: torch.full((*px.shape[:-3], n), PREDICTED + t + k))
    fed = []
    forward = m.transformer.forward

    def spy(context, actions, future):
        fed.append((context[:, :, 0].clone(), future[:, :, 0].clone()))
        assert all((x == x[..., :1]).all() for x in (context, future))  # whole frames, never mixed
        return forward(context, actions, future)

    monkeypatch.setattr(m.transformer, "forward", spy)
    loss = MSC2Loss(m, horizon=k, lambda_zero=0.0, cycle_target=cycle_target, cycle_context=cycle_context)
    loss(td)

    def time(token_id):
        return token_id - PREDICTED if token_id >= PREDICTED else token_id

    # the reference rows have the context Z_0..Z_t; the inverse rows hold a later frame
    inverse = [(ctx, fut) for ctxs, futs in fed for ctx, fut in zip(ctxs.tolist(), futs.tolist())
               if any(time(i) > t for i in ctx)]
    assert len(inverse) == 2
    targets = {t} if cycle_target == "start" else set(range(t, t + k))  # the paper's S_t, or every reversed frame
    for ctx, fut in inverse:
        times = [time(i) for i in ctx]
        assert not set(times) & targets, (times, targets)
        assert times[-1] == t + k  # the inverse rollout starts from the endpoint S^_{t+K}
        if cycle_context == "rollout":
            assert all(i >= PREDICTED for i in ctx)  # the model's own rollout
        else:
            assert all(i < PREDICTED for i in ctx)
        # the documented choice: the last min(C, K) frames after t ("start"), the endpoint ("all")
        width = min(c, k) if cycle_target == "start" else 1
        assert times == list(range(t + k - width + 1, t + k + 1))
        assert fut == list(range(t + k - 1, t - 1, -1))  # teacher-forced Z_{t+K-1}, ..., Z_t (true frames)


def test_cycle_term_starts_from_the_retokenized_rollout_endpoint(monkeypatch):
    """The paper's cycle: the inverse step from the greedy rollout's endpoint (decoded and
    tokenized again) back to Z_t, its cross-entropy by hand; a wrong rollout counts as well."""
    from coco_rl.frames import to_uint8

    m = model()
    m.eval()
    td = clip([[L], [R], [L], [R]], seed=7)
    frames = m.encode(torch.cat([td["pixels"], td["next", "pixels"][:, -1:]], 1))  # (4, 2, N)
    vocab = m.config.tokenizer.vocab_size
    rollout = frames[:, 1:2].clone()
    rollout[2:, :, :5] = (rollout[2:, :, :5] + 1) % vocab  # clips 2 and 3 roll out wrongly
    monkeypatch.setattr(m.transformer, "generate", lambda ctx, act: {"tokens": rollout[: len(ctx)]})
    out = MSC2Loss(m, horizon=1, lambda_zero=0.0)(td.clone())
    end = m.encode(to_uint8(m.decode(rollout[:, 0])))[:, None]  # the endpoint as a real frame would be
    inv = F.one_hot(torch.tensor([[R], [L], [R], [L]]), 4)
    pred = m.predict(end, inv, frames[:, 0:1])
    per_clip = F.cross_entropy(pred["logits"].flatten(0, 2), frames[:, 0:1].flatten(), reduction="none").view(4, -1)
    assert out["loss_cyc"].item() == pytest.approx(per_clip.mean(1).mean().item(), rel=1e-5)
    with pytest.raises(TypeError, match=r"unknown options \['cycle_gate'\]"):
        CoCoLoss(m, cycle_gate=1.0)  # retired (docs/training.md, paired over seeds: tied)


def test_decoded_pixel_loss_matches_a_hand_mixed_code_and_trains_only_the_transformer(monkeypatch):
    m = model(algebra="metaworld")
    batch = clip(torch.rand(2, 3, 4) * 2 - 1, continuous=True)
    loss = PredictionLoss(m, horizon=2, lambda_pix=50.0)
    fut = m.encode(torch.cat([batch["pixels"], batch["next", "pixels"][:, -1:]], 1))[:, 1:3]  # (2, 2, 64)
    # logits that put 0.25 on code 0 and 0.75 on code 999 in every slot: the expected code is
    # the mix of their FSQ values, levels (8, 5, 5, 5): code 0 = (-4, -2, -2, -2), 999 = (3, 2, 2, 2)
    logits = torch.full((2, 2, 64, 1000), -1e4)
    logits[..., 0], logits[..., 999] = math.log(0.25), math.log(0.75)
    logits.requires_grad_(True)
    mixed = torch.tensor([0.25 * -4 + 0.75 * 3, 0.25 * -2 + 0.75 * 2, 0.25 * -2 + 0.75 * 2, 0.25 * -2 + 0.75 * 2])
    target = m.tokenizer.decode_latents(m.tokenizer.fsq.indices_to_codes(fut))
    assert torch.allclose(target.clamp(0, 1), m.decode(fut))
    want = F.mse_loss(m.tokenizer.decode_latents(mixed.expand(2, 2, 64, 4)), target)
    got = loss._pixel_error(logits, fut)
    torch.testing.assert_close(got, want)
    got.backward()
    assert logits.grad.abs().sum() > 0
    # all mass on the target codes: the decoded frames are the target's
    exact = F.one_hot(fut, 1000).float() * 1e4
    assert loss._pixel_error(exact, fut) == 0
    # in the loss: loss_pix = lambda_pix * pix_mse, on the reference branch; the tokenizer gets no gradient
    out = loss(batch)
    torch.testing.assert_close(out["loss_pix"], 50.0 * out["pix_mse"])
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    assert all(p.grad is None for p in m.tokenizer.parameters())
    assert m.transformer.lm_head.weight.grad.abs().sum() > 0
    assert "loss_pix" not in PredictionLoss(model(algebra="metaworld"), horizon=2)(batch).keys()
    with pytest.raises(ValueError, match="lambda_pix"):
        CoCoLoss(m, horizon=2, lambda_pix=-1.0)


def test_decode_latents_frozen_keeps_the_tokenizer_out_of_the_graph():
    m = model(algebra="metaworld")
    q = torch.randn(1, 64, 4, requires_grad=True)
    m.tokenizer.decode_latents(q).sum().backward()
    assert q.grad.abs().sum() > 0 and all(p.grad is None for p in m.tokenizer.parameters())
    m.tokenizer.decode_latents(q, frozen=False).sum().backward()
    assert all(p.grad is not None for p in m.tokenizer.decoder.parameters())
    with pytest.raises(ValueError, match="latents must be"):
        m.tokenizer.decode_latents(torch.zeros(1, 63, 4))

import math

import pytest
import torch
import torch.nn.functional as F

from coco_rl.models import TransformerConfig, WorldTransformer, make_transformer


DECODINGS = ["frame", "token", "refine"]  # "refine": frame decoding with a two-pass intra-frame refiner


def make(discrete=True, **kw):
    torch.manual_seed(0)
    if kw.get("decoding") == "refine":
        kw = {"refine_layers": 1, "refine_passes": 2, **kw, "decoding": "frame"}
    cfg = TransformerConfig.tiny(vocab_size=40, tokens_per_frame=9, action_dim=4, discrete=discrete, max_frames=6, **kw)
    return make_transformer(cfg).double().eval()


def actions(b, k, discrete=True):
    if discrete:
        return F.one_hot(torch.randint(0, 4, (b, k)), 4)
    return torch.rand(b, k, 4, dtype=torch.float64) * 2 - 1


@pytest.mark.parametrize("discrete", [True, False])
@pytest.mark.parametrize("decoding", DECODINGS)
def test_cache_modes_generate_identical_tokens(discrete, decoding):
    net = make(discrete, decoding=decoding)
    if not discrete:  # give the zero-initialised action pathway some effect
        torch.nn.init.normal_(net.action_emb.weight, std=0.5)
    ctx = torch.randint(0, 40, (3, 2, 9))
    act = actions(3, 4, discrete)
    full = net.generate(ctx, act, cache="full")
    frame = net.generate(ctx, act, cache="frame")
    none = net.generate(ctx, act, cache="none")
    assert torch.equal(full["tokens"], frame["tokens"]) and torch.equal(full["tokens"], none["tokens"])
    assert torch.allclose(full["reward"], none["reward"]) and torch.allclose(full["termination_logit"], none["termination_logit"])
    # sampling draws the same tokens when the generator is seeded the same way
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    s1 = net.generate(ctx, act, temperature=1.5, top_k=7, generator=g1)
    s2 = net.generate(ctx, act, temperature=1.5, top_k=7, generator=g2, cache="none")
    assert torch.equal(s1["tokens"], s2["tokens"])
    assert not torch.equal(s1["tokens"], full["tokens"])


@pytest.mark.parametrize("decoding", ["frame", "token"])
def test_teacher_forcing_matches_greedy_generation(decoding):
    net = make(decoding=decoding)
    ctx = torch.randint(0, 40, (2, 1, 9))
    act = actions(2, 3)
    gen = net.generate(ctx, act)
    out = net(ctx, act, gen["tokens"])
    assert torch.equal(out["logits"].argmax(-1), gen["tokens"])
    assert torch.allclose(out["reward"], gen["reward"])
    assert out["hidden"].shape == (2, 3, 9, 128)
    # hidden states reshape to the 3x3 token grid for ASC2
    assert out["hidden"].reshape(2, 3, 3, 3, 128).shape[2:4] == (3, 3)


@pytest.mark.parametrize("passes,threshold", [(1, 0.5), (3, 0.9), (2, 1.0)])
def test_refined_generation_commits_the_confident_slots_and_refines_the_rest(passes, threshold):
    """Greedy generation with a refiner, rebuilt by hand from the teacher-forced pass over
    the generated frames (frame f's states depend only on frames before it): the trunk's
    argmax, committed where its probability reaches the threshold; then up to ``passes``
    refiner passes over the uncommitted slots (masked), committing picks that reach the
    threshold, all of them in the last pass."""
    net = make(decoding="refine", refine_passes=passes, refine_threshold=threshold)
    with torch.no_grad():  # a refiner far from the trunk, so that refining changes frames
        torch.nn.init.normal_(net.refiner.token_emb.weight, std=1.0)
        torch.nn.init.normal_(net.refiner.lm_head.weight, std=0.5)
    ctx, act = torch.randint(0, 40, (3, 1, 9)), actions(3, 4)
    gen = net.generate(ctx, act)["tokens"]
    out = net(ctx, act, gen)
    assert "refined_logits" not in out.keys()  # eval mode: no training objective
    probs = out["logits"].softmax(-1)
    tokens = probs.argmax(-1)
    done = probs.max(-1).values >= threshold
    for p in range(passes):
        new = net.refiner(out["hidden"], torch.where(done, tokens, torch.full_like(tokens, 40))).softmax(-1)
        tokens = torch.where(done, tokens, new.argmax(-1))
        done = done | (new.max(-1).values >= threshold) | (p == passes - 1)
    assert torch.equal(tokens, gen)
    assert not torch.equal(out["logits"].argmax(-1), gen)  # the refiner changed some tokens


def test_refiner_training_masks_a_uniform_share_per_frame():
    """``mask_share``: a share r ~ U(0, 1) of each frame's slots, at least one. The count of a
    frame's 9 slots is X = max(B, 1), B ~ Binomial(9, r) with r ~ U(0, 1) (one share per
    frame): P(B = 0) = E[(1 - r)^9] = 1/10, E[B] = 4.5, E[B^2] = E[9 r (1 - r) + 81 r^2] = 28.5,
    so E[X] = 4.6, E[X^2] = 28.6 and Var X = 7.44 (a share per slot would give 9/4).
    Training mode returns the refiner's logits and the mask it used."""
    net = make(decoding="refine")
    torch.manual_seed(0)
    mask = net.refiner.mask_share(torch.zeros(20000, 9, dtype=torch.long))
    frac = mask.double().mean(1)
    assert bool(mask.any(1).all())
    assert abs(float(frac.mean()) - 4.6 / 9) < 0.006
    assert abs(float(frac.var()) - 7.44 / 81) < 0.004
    net.train()
    out = net(torch.randint(0, 40, (2, 1, 9)), actions(2, 2), torch.randint(0, 40, (2, 2, 9)))
    assert out["refined_logits"].shape == (2, 2, 9, 40) and out["refine_mask"].dtype == torch.bool


def test_copy_logit_adds_its_gain_to_the_current_token_and_generation_agrees():
    net = make(False, copy_logit=2.5)
    torch.nn.init.normal_(net.action_emb.weight, std=0.5)
    ctx = torch.randint(0, 40, (2, 1, 9))
    act = actions(2, 3, False)
    future = torch.randint(0, 40, (2, 3, 9))
    out = net(ctx, act, future)
    # by hand: the plain head's logits, plus 2.5 at the token each slot holds
    plain = net.lm_head(out["hidden"])
    current = torch.cat([ctx, future[:, :-1]], 1)  # block f holds frame f and predicts f + 1
    want = plain + 2.5 * F.one_hot(current, 40).double()
    torch.testing.assert_close(out["logits"], want)
    # a huge gain makes the greedy model a copier
    with torch.no_grad():
        net.copy_gain.fill_(1e4)
    gen = {c: net.generate(ctx, act, cache=c)["tokens"] for c in ("full", "frame", "none")}
    assert all(torch.equal(g, ctx[:, :1].expand(2, 3, 9)) for g in gen.values())
    with torch.no_grad():
        net.copy_gain.fill_(0.7)
    gen = {c: net.generate(ctx, act, cache=c)["tokens"] for c in ("full", "frame", "none")}
    assert torch.equal(gen["full"], gen["frame"]) and torch.equal(gen["full"], gen["none"])
    assert torch.equal(net(ctx, act, gen["full"])["logits"].argmax(-1), gen["full"])
    # off by default (old checkpoints have no such parameter), and frame decoding only
    assert make().copy_gain is None and "copy_gain" not in dict(make().named_parameters())
    with pytest.raises(ValueError, match="copy_logit"):
        TransformerConfig(copy_logit=1.0, decoding="token")


@pytest.mark.parametrize("decoding", DECODINGS)
def test_top_k_one_is_greedy(decoding):
    net = make(decoding=decoding)
    ctx = torch.randint(0, 40, (2, 1, 9))
    act = actions(2, 2)
    assert torch.equal(net.generate(ctx, act, temperature=1.0, top_k=1)["tokens"], net.generate(ctx, act)["tokens"])


def test_causality_future_does_not_leak():
    net = make(decoding="token")
    ctx = torch.randint(0, 40, (1, 1, 9))
    act = actions(1, 2)
    fut = torch.randint(0, 40, (1, 2, 9))
    a = net(ctx, act, fut)["logits"]
    fut2 = fut.clone()
    fut2[0, 1, 5:] = (fut2[0, 1, 5:] + 1) % 40
    b = net(ctx, act, fut2)["logits"]
    # logits predicting tokens up to index 5 of frame 1 only see tokens < 5
    assert torch.equal(a[0, 0], b[0, 0]) and torch.equal(a[0, 1, :6], b[0, 1, :6])
    assert not torch.equal(a[0, 1, 6:], b[0, 1, 6:])


def test_frame_decoding_is_block_causal():
    """Frame decoding: every logit of future frame f sees frames < f whole, nothing of f or later."""
    net = make(decoding="frame")
    ctx = torch.randint(0, 40, (1, 1, 9))
    act = actions(1, 3)
    fut = torch.randint(0, 40, (1, 3, 9))
    a = net(ctx, act, fut)["logits"]
    late = fut.clone()
    late[0, 1, 5] = (late[0, 1, 5] + 1) % 40  # one token of future frame 1
    b = net(ctx, act, late)["logits"]
    assert torch.equal(a[0, :2], b[0, :2])  # frames 0 and 1 are predicted without it
    assert (a[0, 2] - b[0, 2]).abs().amax(-1).gt(0).all()  # every slot of frame 2 sees all of frame 1
    last = fut.clone()
    last[0, 2] = (last[0, 2] + 1) % 40  # the last frame is only a target
    assert torch.equal(a, net(ctx, act, last)["logits"])
    # one block of N positions per frame that has a successor: C + K - 1 blocks
    assert net.config.frame_len == 9
    # the grid convolution mixes the cells of one frame only (it is on by default)
    assert net.blocks[0].grid_conv is not None and net.blocks[0].grid == 3


@pytest.mark.parametrize("decoding", DECODINGS)
def test_actions_condition_discrete_and_continuous_starts_neutral(decoding):
    net = make(discrete=True, decoding=decoding)
    ctx = torch.randint(0, 40, (1, 1, 9))
    fut = torch.randint(0, 40, (1, 1, 9))
    l0 = net(ctx, F.one_hot(torch.tensor([[0]]), 4), fut)["logits"]
    l1 = net(ctx, F.one_hot(torch.tensor([[1]]), 4), fut)["logits"]
    assert not torch.allclose(l0, l1)
    cont = make(discrete=False, decoding=decoding)
    c0 = cont(ctx, torch.zeros(1, 1, 4, dtype=torch.float64), fut)["logits"]
    c1 = cont(ctx, torch.ones(1, 1, 4, dtype=torch.float64), fut)["logits"]
    assert torch.equal(c0, c1)  # zero-initialised linear action map


@pytest.mark.parametrize("decoding", DECODINGS)
def test_errors(decoding):
    net = make(decoding=decoding)
    ctx = torch.randint(0, 40, (1, 2, 9))
    with pytest.raises(ValueError, match="exceed max_frames"):
        net(ctx, actions(1, 5), torch.randint(0, 40, (1, 5, 9)))
    with pytest.raises(ValueError, match=r"6 context frames leave no room to imagine \(max_frames=6\)"):
        net.generate(torch.randint(0, 40, (1, 6, 9)), actions(1, 1))
    with pytest.raises(ValueError, match=r"int64 \[B, C, 9\]"):
        net.generate(ctx[..., :8], actions(1, 1))
    with pytest.raises(ValueError, match="last dim 4"):
        net(ctx, torch.zeros(1, 1, 3), ctx[:, :1])
    with pytest.raises(ValueError, match="2 actions for 1 future"):
        net(ctx, actions(1, 2), ctx[:, :1])
    with pytest.raises(ValueError, match="divisible"):
        TransformerConfig(n_embd=100, n_head=3)
    with pytest.raises(ValueError, match="decoding must be 'frame' or 'token', got 'mask'"):
        TransformerConfig(decoding="mask")
    with pytest.raises(ValueError, match="grid_conv needs a square token grid, got tokens_per_frame=10"):
        TransformerConfig(tokens_per_frame=10, decoding="frame")
    TransformerConfig(tokens_per_frame=10, decoding="frame", grid_conv=False)  # no grid, no convolution
    TransformerConfig(tokens_per_frame=10, decoding="token")  # token decoding never convolves
    with pytest.raises(ValueError, match="the refiner needs frame decoding"):
        TransformerConfig(decoding="token", refine_layers=1)
    with pytest.raises(ValueError, match="refine_passes=0"):
        TransformerConfig(refine_layers=1, refine_passes=0)
    with pytest.raises(ValueError, match=r"refine_threshold=1.5 must be in \(0, 1\]"):
        TransformerConfig(refine_layers=1, refine_threshold=1.5)


def test_presets_sizes():
    tiny = WorldTransformer(TransformerConfig.tiny())
    big = TransformerConfig.ivideogpt()
    assert (big.n_layer, big.n_embd, big.n_head) == (12, 768, 12)
    assert 0.5e6 < tiny.num_params() < 5e6


@pytest.mark.parametrize("cache", ["full", "frame", "none"])
@pytest.mark.parametrize("decoding", DECODINGS)
def test_rows_of_different_lengths_imagine_as_alone(cache, decoding):
    from coco_rl.models.window import FrameWindow, WindowImaginer

    net = make(decoding=decoding)
    g = torch.Generator().manual_seed(5)
    long_ctx = torch.randint(0, 40, (1, 3, 9), generator=g)
    short_ctx = torch.randint(0, 40, (1, 1, 9), generator=g)
    act = actions(2, 4)
    # row 0 holds one context frame, row 1 three: row 0 is left-padded by two frames
    a = FrameWindow.start(short_ctx, 6, 4, act.dtype)
    b = FrameWindow.start(long_ctx, 6, 4, act.dtype)
    win = FrameWindow(*(torch.cat([x, y]) for x, y in zip(
        (a.tokens, a.actions, a.frames, a.context), (b.tokens, b.actions, b.frames, b.context))))
    imaginer = WindowImaginer(net)
    new = []
    for k in range(4):  # row 1 slides from the fourth frame on, row 0 does not
        tok, _, _, win = imaginer.step(win, act[:, k], cache=cache)
        new.append(tok)
    new = torch.stack(new, 1)
    assert win.frames.tolist() == [5, 6] and win.context.tolist() == [1, 2]
    assert torch.equal(new[0], net.generate(short_ctx, act[:1], cache="none")["tokens"][0])
    assert torch.equal(new[1], net.generate(long_ctx, act[1:], cache="none")["tokens"][0])


def test_top_k_sampling_follows_the_renormalised_softmax():
    """Frequencies of ``_pick`` against the closed form: softmax(l / T) over the top k only."""
    logits = torch.tensor([0.0, 1.0, 2.0, 3.0, 0.5]).expand(20000, 5)
    g = torch.Generator().manual_seed(0)
    picks = WorldTransformer._pick(logits, 2.0, 3, g)
    freq = torch.bincount(picks, minlength=5).double() / len(picks)
    kept = torch.tensor([1.0, 2.0, 3.0]) / 2.0
    expected = torch.zeros(5, dtype=torch.float64)
    expected[[1, 2, 3]] = (kept.exp() / kept.exp().sum()).double()
    assert freq[0] == 0 and freq[4] == 0  # outside the top 3: never drawn
    assert torch.allclose(freq, expected, atol=0.015)
    # without top_k: the whole softmax
    free = torch.bincount(WorldTransformer._pick(logits, 1.0, None, g), minlength=5).double() / len(picks)
    assert torch.allclose(free, logits[0].softmax(-1).double(), atol=0.015)


def _rollout(net, win, acts, *, share, cache="full", **pick):
    from coco_rl.models.window import WindowImaginer

    imaginer = WindowImaginer(net, share=share)
    out = []
    for k in range(acts.shape[1]):
        *step, win = imaginer.step(win, acts[:, k], cache=cache, **pick)
        out.append(step)
    return [torch.stack(z, 1) for z in zip(*out)], imaginer


@pytest.mark.parametrize("cache", ["full", "frame"])
@pytest.mark.parametrize("decoding", DECODINGS)
def test_shared_candidates_imagine_as_alone_and_run_each_history_once(cache, decoding):
    """Planner candidates: two contexts (one with two frames, one with one) expanded to 8
    candidates each, with discrete actions drawn from few sequences. Sharing must give the
    unshared tokens, rewards and terminations, and run exactly one row per distinct
    (context, action prefix), counted here by hand with a set of tuples."""
    from coco_rl.models.window import FrameWindow

    net = make(decoding=decoding)
    g = torch.Generator().manual_seed(1)
    a = FrameWindow.start(torch.randint(0, 40, (1, 2, 9), generator=g), 6, 4, torch.long)
    b = FrameWindow.start(torch.randint(0, 40, (1, 1, 9), generator=g), 6, 4, torch.long)
    one = FrameWindow(*(torch.cat([x, y]) for x, y in zip(
        (a.tokens, a.actions, a.frames, a.context), (b.tokens, b.actions, b.frames, b.context))))
    s = 8
    win = FrameWindow(*(z.repeat_interleave(s, 0) for z in (one.tokens, one.actions, one.frames, one.context)))
    seqs = torch.randint(0, 4, (2 * s, 3), generator=g) % torch.tensor([2, 3, 4])  # prefixes repeat early
    acts = F.one_hot(seqs, 4)
    (tok, rew, term), shared = _rollout(net, win, acts, share=True, cache=cache)
    (tok0, rew0, term0), alone = _rollout(net, win, acts, share=False, cache=cache)
    assert torch.equal(tok, tok0) and torch.allclose(rew, rew0) and torch.allclose(term, term0)
    distinct = sum(len({(r // s, *seqs[r, : k + 1].tolist()) for r in range(2 * s)}) for k in range(3))
    assert shared.rows_computed == distinct < 3 * 2 * s
    assert alone.rows_computed == shared.rows_requested == 3 * 2 * s
    if cache == "full":
        assert shared.hits == alone.hits == 2


@pytest.mark.parametrize("decoding", DECODINGS)
def test_shared_prefill_keeps_sampling_per_row(decoding):
    """Sampled steps never merge rows (equal rows must draw independently): the same seeded
    draws with and without sharing, and duplicated rows do not all draw the same frame."""
    from coco_rl.models.window import FrameWindow

    net = make(decoding=decoding)
    win = FrameWindow.start(torch.randint(0, 40, (1, 2, 9)).expand(6, -1, -1), 6, 4, torch.long)
    acts = F.one_hot(torch.zeros(6, 2, dtype=torch.long), 4)
    pick = dict(temperature=2.0, top_k=20)
    (tok, _, _), shared = _rollout(net, win, acts, share=True, generator=torch.Generator().manual_seed(4), **pick)
    (tok0, _, _), _ = _rollout(net, win, acts, share=False, generator=torch.Generator().manual_seed(4), **pick)
    assert torch.equal(tok, tok0)
    assert shared.rows_computed == shared.rows_requested == 12
    assert len({tuple(r) for r in tok[:, 0].tolist()}) > 1


@pytest.mark.parametrize("decoding", DECODINGS)
def test_mean_readout_rounds_each_digits_expectation(decoding):
    # vocab 40 = levels (2, 4, 5), digit offsets (1, 2, 2): code c has FSQ values
    # (c % 2 - 1, (c // 2) % 4 - 2, (c // 8) % 5 - 2)
    net = make(decoding=decoding, readout="mean", code_levels=(2, 4, 5))
    logits = torch.full((3, 40), -1e4, dtype=torch.float64)
    # half on code 3 (values 0, -1, -2) and half on code 39 (0, 1, 2): the mean (0, 0, 0) is code 1 + 2*2 + 8*2 = 21
    logits[0, 3] = logits[0, 39] = 0.0
    # 0.7 on code 0 (-1, -2, -2), 0.3 on code 7 (0, 1, -2): means -0.7, -1.1, -2 round to -1, -1, -2: code 0 + 2 + 0 = 2
    logits[1, 0], logits[1, 7] = math.log(0.7), math.log(0.3)
    # all on one code: the code itself, as argmax
    logits[2, 17] = 0.0
    assert net.mean_code(logits).tolist() == [21, 2, 17]
    assert make(decoding=decoding)._pick(logits, 0.0, None, None).tolist()[2] == 17
    # greedy generation uses it, and stays cache-consistent
    ctx = torch.randint(0, 40, (2, 1, 9))
    act = actions(2, 2)
    gen = {m: net.generate(ctx, act, cache=m)["tokens"] for m in ("full", "none")}
    assert torch.equal(gen["full"], gen["none"])
    with pytest.raises(ValueError, match="readout"):
        make(readout="median")
    with pytest.raises(ValueError, match="code_levels"):
        make(readout="mean", code_levels=(2, 4))


def test_set_readout_switches_a_trained_model_to_the_built_readout():
    torch.manual_seed(0)
    trained = make(code_levels=(2, 4, 5))  # argmax, as trained
    built = make(readout="mean", code_levels=(2, 4, 5))
    built.load_state_dict(trained.state_dict())  # the code table is not in the state: both load strictly
    ctx, act = torch.randint(0, 40, (3, 1, 9)), actions(3, 2)
    argmax = trained.generate(ctx, act)["tokens"]
    trained.set_readout("mean")
    assert trained.config.readout == "mean"
    mean = trained.generate(ctx, act)["tokens"]
    assert torch.equal(mean, built.generate(ctx, act)["tokens"]) and not torch.equal(mean, argmax)
    trained.set_readout("argmax")
    assert torch.equal(trained.generate(ctx, act)["tokens"], argmax)
    with pytest.raises(ValueError, match="readout"):
        trained.set_readout("median")
    with pytest.raises(ValueError, match="code_levels"):
        make(code_levels=(2, 4)).set_readout("mean")


@pytest.mark.parametrize("decoding", DECODINGS)
def test_detached_heads_keep_their_losses_out_of_the_trunk(decoding):
    torch.manual_seed(0)
    ctx, fut = torch.randint(0, 40, (2, 1, 9)), torch.randint(0, 40, (2, 2, 9))
    act = actions(2, 2)
    grads = {}
    for detach in (False, True):
        net = make(decoding=decoding, detach_heads=detach)
        out = net(ctx, act, fut)
        (out["reward"].square().sum() + out["termination_logit"].sum()).backward()
        grads[detach] = {n: p.grad for n, p in net.named_parameters()}
        # the same weights give the same outputs either way (make() seeds)
        grads[detach]["reward"] = out["reward"].detach()
    assert torch.equal(grads[False]["reward"], grads[True]["reward"])
    trunk = [n for n in grads[True] if n.startswith("blocks.")]
    assert trunk and all(grads[False][n] is not None and grads[False][n].abs().sum() > 0 for n in trunk)
    assert all(grads[True][n] is None for n in trunk)
    assert grads[True]["reward_head.weight"].abs().sum() > 0 and grads[True]["termination_head.weight"].abs().sum() > 0


def test_slot_reward_head_reads_where_things_are():
    # the linear head reads the slots' mean, so permuting the slots leaves its reward as is;
    # the slot head reads each slot, so the same states in other places give another reward
    torch.manual_seed(0)
    hidden = torch.randn(3, 9, 128, dtype=torch.float64)
    perm = torch.randperm(9)
    for head, invariant in (("linear", True), ("slots", False)):
        net = make(reward_head=head)
        got, moved = net.reward(hidden, hidden.mean(1)), net.reward(hidden[:, perm], hidden[:, perm].mean(1))
        assert got.shape == (3, 1)
        assert torch.allclose(got, moved) == invariant
    # generation's cached and uncached steps give the forward pass's rewards
    net = make(reward_head="slots", detach_heads=True)
    ctx, act = torch.randint(0, 40, (2, 1, 9)), actions(2, 3)
    full, none = net.generate(ctx, act, cache="full"), net.generate(ctx, act, cache="none")
    torch.testing.assert_close(full["reward"], none["reward"])
    fwd = net(ctx, act, full["tokens"])
    torch.testing.assert_close(fwd["reward"], full["reward"])
    # its loss reaches the head only
    fwd["reward"].sum().backward()
    assert all(p.grad is None for n, p in net.named_parameters() if n.startswith("blocks."))
    assert net.reward_head.mlp[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="frame decoding"):
        make(reward_head="slots", decoding="token")
    with pytest.raises(ValueError, match="reward_head"):
        make(reward_head="conv")

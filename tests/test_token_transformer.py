"""The two decodings as two classes: ``make_transformer`` picks the class ``decoding`` names,
and for fixed seeds both give, to the digit, what the single class with a ``decoding``
switch gave before (the recorded values below came from that class, commit 2cef7c7)."""

import hashlib

import pytest
import torch
import torch.nn.functional as F

from coco_rl.cli import set_options
from coco_rl.models import (CoCoWorldModel, TokenTransformer, TransformerConfig, WorldModelConfig, WorldTransformer,
                            make_transformer)
from coco_rl.models.window import FrameWindow, WindowImaginer

CASES = {
    "frame": dict(decoding="frame"),
    "frame_all": dict(decoding="frame", copy_logit=0.5, reward_head="slots",
                      code_levels=(4, 8), readout="mean", detach_heads=True),
    "token": dict(decoding="token"),
    "token_all": dict(decoding="token", code_levels=(4, 8), readout="mean", detach_heads=True),
}


def _r(x) -> float:
    return float(f"{float(x):.10g}")


def _flat(t: torch.Tensor) -> str:
    return " ".join(map(str, t.flatten().tolist()))


def digest(case: str, discrete: bool) -> dict:
    """Weights, teacher-forced outputs, greedy and sampled generation past ``max_frames``, and a
    left-padded window stepped with and without the KV cache, of a seeded model."""
    torch.manual_seed(0)
    cfg = TransformerConfig.tiny(vocab_size=32, tokens_per_frame=4, action_dim=3, discrete=discrete,
                                 max_frames=4, n_layer=2, n_head=2, n_embd=32, **CASES[case])
    net = make_transformer(cfg).double().eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in net.parameters():  # the zero-initialised parts (continuous actions, sof) get some effect
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.05)
    names = ",".join(net.state_dict().keys())
    params = sum(_r(p.detach().sum()) * (i + 1) for i, (_, p) in enumerate(net.named_parameters()))
    ctx = torch.randint(0, 32, (2, 2, 4), generator=g)
    fut = torch.randint(0, 32, (2, 2, 4), generator=g)
    if discrete:
        act = F.one_hot(torch.randint(0, 3, (2, 6), generator=g), 3)
    else:
        act = torch.rand(2, 6, 3, generator=g, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        out = net(ctx, act[:, :2], fut)
    lg = out["logits"]
    wave = torch.arange(lg.numel(), dtype=torch.float64).view(lg.shape).cos()
    gen = net.generate(ctx, act)
    smp = net.generate(ctx, act, temperature=1.0, top_k=5, generator=torch.Generator().manual_seed(2))
    # row 0 holds 3 frames (1 of them context), row 1 one context frame
    win = FrameWindow(torch.randint(0, 32, (2, 4, 4), generator=g), act[:, :4].clone(), torch.tensor([3, 1]),
                      torch.tensor([1, 1]))
    padded = []
    for mode in ("full", "none"):
        imaginer, w, toks = WindowImaginer(net), win, []
        for k in range(3):
            new, _, _, w = imaginer.step(w, act[:, k], cache=mode)
            toks.append(new)
        padded.append(_flat(torch.stack(toks, 1)))
    assert padded[0] == padded[1]
    return {
        "names": hashlib.sha256(names.encode()).hexdigest()[:16],
        "params": _r(params),
        "logits": [_r(lg.sum()), _r((lg * wave).sum())],
        "hidden": _r(out["hidden"].sum()),
        "reward": [_r(x) for x in out["reward"].flatten()],
        "termination": [_r(x) for x in out["termination_logit"].flatten()],
        "tokens": _flat(gen["tokens"]),
        "gen_reward": _r(gen["reward"].sum()),
        "sampled": _flat(smp["tokens"]),
        "padded": padded[0],
    }


def world_model_digest(decoding: str) -> dict:
    """A seeded tiny world model's imagination past ``max_frames``."""
    torch.manual_seed(0)
    m = CoCoWorldModel(set_options(WorldModelConfig.preset("tiny", horizon=2), {"transformer.decoding": decoding})).eval()
    g = torch.Generator().manual_seed(3)
    ctx = torch.randint(0, 1000, (2, 1, 64), generator=g)
    out = m.imagine(ctx, F.one_hot(torch.randint(0, 4, (2, 4), generator=g), 4), decode=False)
    return {"tokens_sum": int(out["tokens"].sum()),
            "tokens_w": int((out["tokens"] * torch.arange(256).view(1, 4, 64)).sum()),
            "reward": _r(out["reward"].double().sum())}


# digest() and world_model_digest() at commit 2cef7c7 (one class, a `decoding` switch; the "_all" cases
# recorded there again without the digit head, retired since)
RECORDED = {'frame_all_c': {'gen_reward': -0.5721694586,
                 'hidden': -3.454574397,
                 'logits': [37.51480022, 3.689454666],
                 'names': 'dc0a62f6a8252b31',
                 'padded': '13 13 13 18 13 13 17 17 13 13 14 13 13 14 14 17 13 13 14 13 14 13 14 17',
                 'params': 2516.387019,
                 'reward': [-0.01627652469, 0.01379487784, -0.07949863159, -0.07017952176],
                 'sampled': '17 6 20 28 17 6 12 22 0 6 20 20 1 0 20 23 6 0 14 23 23 0 20 28 23 26 6 11 17 30 1 28 17 '
                            '23 30 6 23 30 30 6 6 0 23 6 6 0 30 17',
                 'termination': [-3.937110084, -4.353647818, -4.232120819, -4.355119256],
                 'tokens': '13 13 13 17 13 13 17 17 13 13 14 13 14 13 14 18 14 13 14 13 14 13 14 13 13 14 13 17 14 '
                           '14 14 18 14 13 14 13 13 14 18 18 13 13 13 13 13 13 17 17'},
 'frame_all_d': {'gen_reward': -0.4193655549,
                 'hidden': -4.533304493,
                 'logits': [53.14605183, 7.525586866],
                 'names': 'dc0a62f6a8252b31',
                 'padded': '13 13 18 17 13 13 14 18 14 13 14 13 13 13 14 13 13 13 13 17 14 13 14 18',
                 'params': 2517.814555,
                 'reward': [-0.04490193787, -0.02621231338, -0.05914852271, -0.0339100208],
                 'sampled': '1 1 23 11 1 23 9 22 28 0 6 6 1 0 6 28 23 0 1 28 0 28 30 28 28 28 17 27 0 1 23 28 1 28 1 '
                            '23 23 6 23 28 6 1 20 1 6 1 23 30',
                 'termination': [-4.182117647, -4.324977491, -4.079282947, -4.460881883],
                 'tokens': '13 13 13 17 14 13 14 18 14 13 14 14 14 13 14 17 14 13 14 18 13 13 14 17 13 13 13 13 13 '
                           '13 13 17 14 13 14 17 13 13 13 17 13 13 13 17 14 13 14 18'},
 'frame_c': {'gen_reward': 0.9823299438,
             'hidden': -7.707548429,
             'logits': [0.1768385272, -2.638555834],
             'names': 'bc96e9a0a95443f9',
             'padded': '20 20 22 30 22 20 20 30 20 20 22 20 20 20 20 22 21 20 22 22 20 20 22 20',
             'params': 2477.484544,
             'reward': [0.1874129318, 0.1586689167, 0.08821998176, -0.1057773587],
             'sampled': '22 18 11 18 22 20 14 30 31 20 22 22 8 14 20 18 9 14 31 18 9 25 9 4 9 18 22 20 8 20 18 4 21 '
                        '22 18 23 20 22 20 18 20 14 30 18 23 20 18 4',
             'termination': [-4.005091138, -4.052535434, -3.842899304, -3.897010544],
             'tokens': '22 20 21 22 20 20 22 30 20 20 20 20 20 20 22 22 22 20 30 30 20 20 30 30 20 20 8 22 20 20 20 '
                       '20 22 20 22 22 20 20 22 20 20 20 20 22 20 20 22 30'},
 'frame_d': {'gen_reward': 1.336505237,
             'hidden': -7.469158572,
             'logits': [-0.017990582, -5.343710017],
             'names': 'bc96e9a0a95443f9',
             'padded': '20 20 8 4 22 20 22 18 20 20 22 18 20 20 20 20 20 20 20 23 20 20 22 18',
             'params': 2478.084912,
             'reward': [0.2085059128, -0.0242664145, 0.05815559411, -0.02806534199],
             'sampled': '22 20 21 18 22 30 23 18 23 9 22 4 23 18 22 22 22 9 27 20 20 22 14 27 9 23 22 4 21 20 22 23 '
                        '20 22 21 20 21 20 20 22 23 22 23 4 21 20 22 23',
             'termination': [-4.033710374, -3.833801299, -4.128295152, -4.139928372],
             'tokens': '27 20 22 22 18 20 22 22 20 20 22 20 20 20 20 22 20 20 22 4 22 20 22 22 20 20 20 9 20 20 20 '
                       '20 20 20 22 22 22 20 22 22 20 20 22 30 22 20 22 22'},
 'token_all_c': {'gen_reward': -4.438913218,
                 'hidden': -1.911830503,
                 'logits': [17.70611303, -2.360034984],
                 'names': '97d0596880f7b98e',
                 'padded': '14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13',
                 'params': 2092.001589,
                 'reward': [-0.1059103676, -0.4547983794, -0.1958022838, -0.325939536],
                 'sampled': '7 27 6 27 11 11 13 11 1 12 7 11 11 12 11 5 31 30 5 19 8 22 1 6 31 5 19 22 8 11 27 13 18 '
                            '12 2 5 11 27 1 5 8 11 10 11 28 1 8 19',
                 'termination': [-4.101152187, -3.717835867, -3.993380549, -3.95723432],
                 'tokens': '14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 '
                           '13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13'},
 'token_all_d': {'gen_reward': -4.385261041,
                 'hidden': -2.162377415,
                 'logits': [22.4376523, -4.275938511],
                 'names': '97d0596880f7b98e',
                 'padded': '14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13',
                 'params': 2090.022977,
                 'reward': [-0.1068288315, -0.4473865284, -0.1858949634, -0.3235115595],
                 'sampled': '5 12 28 13 11 11 13 6 26 5 19 22 28 26 11 13 28 27 7 27 8 12 26 11 7 25 5 4 0 19 27 12 '
                            '7 12 7 11 28 26 2 11 2 12 28 5 11 21 27 6',
                 'termination': [-4.098665405, -3.720839399, -3.980199776, -3.934416105],
                 'tokens': '14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 '
                           '13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13 14 13'},
 'token_c': {'gen_reward': -3.746783332,
             'hidden': -1.911830503,
             'logits': [17.70611303, -2.360034984],
             'names': '97d0596880f7b98e',
             'padded': '7 12 2 11 28 11 2 11 28 1 7 5 18 21 2 6 7 12 5 5 18 12 2 12',
             'params': 2092.001589,
             'reward': [-0.1059103676, -0.4547983794, -0.1958022838, -0.325939536],
             'sampled': '7 27 6 27 11 11 13 11 1 12 7 11 11 12 11 5 31 30 5 19 8 22 1 6 31 5 19 22 8 11 27 13 18 12 '
                        '2 5 11 27 1 5 8 11 10 11 28 1 8 19',
             'termination': [-4.101152187, -3.717835867, -3.993380549, -3.95723432],
             'tokens': '7 12 5 5 11 21 27 5 28 11 2 11 28 11 1 8 7 12 7 6 8 11 2 8 31 27 27 5 7 11 11 27 18 11 2 11 '
                       '7 12 7 5 7 12 7 5 7 12 11 27'},
 'token_d': {'gen_reward': -0.8654255769,
             'hidden': -2.162377415,
             'logits': [22.4376523, -4.275938511],
             'names': '97d0596880f7b98e',
             'padded': '7 12 11 27 7 12 2 12 2 12 2 12 7 21 24 27 7 12 5 5 11 21 27 5',
             'params': 2090.022977,
             'reward': [-0.1068288315, -0.4473865284, -0.1858949634, -0.3235115595],
             'sampled': '5 12 28 13 11 11 13 6 26 5 19 22 28 26 11 13 28 27 7 27 8 12 26 11 7 25 5 4 0 19 27 12 7 12 '
                        '7 11 28 26 2 11 2 12 28 5 11 21 27 6',
             'termination': [-4.098665405, -3.720839399, -3.980199776, -3.934416105],
             'tokens': '7 12 5 5 7 12 7 5 2 11 2 11 11 12 2 11 7 12 2 11 7 12 2 11 7 12 5 5 7 11 11 27 7 12 7 5 7 12 '
                       '2 11 2 12 2 11 2 12 2 12'},
 'wm_frame': {'reward': -0.517926231, 'tokens_sum': 219456, 'tokens_w': 27807683},
 'wm_token': {'reward': 1.996675134, 'tokens_sum': 266541, 'tokens_w': 34772202}}


def _close(a, b):
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return a == pytest.approx(b, rel=1e-7, abs=1e-9)
    return a == b


@pytest.mark.parametrize("discrete", [True, False])
@pytest.mark.parametrize("case", list(CASES))
def test_each_decoding_gives_what_the_single_class_gave(case, discrete):
    got = digest(case, discrete)
    want = RECORDED[f"{case}_{'d' if discrete else 'c'}"]
    assert got.keys() == want.keys()
    for key in want:
        assert _close(got[key], want[key]), (key, got[key], want[key])


@pytest.mark.parametrize("decoding", ["frame", "token"])
def test_world_model_imagines_what_it_imagined(decoding):
    got, want = world_model_digest(decoding), RECORDED[f"wm_{decoding}"]
    assert got.keys() == want.keys() and all(_close(got[k], want[k]) for k in want), (got, want)


def test_make_transformer_builds_the_class_decoding_names():
    frame = TransformerConfig.tiny(vocab_size=20, tokens_per_frame=4)
    token = TransformerConfig.tiny(vocab_size=20, tokens_per_frame=4, decoding="token")
    assert type(make_transformer(frame)) is WorldTransformer and type(make_transformer(token)) is TokenTransformer
    with pytest.raises(ValueError, match=r"WorldTransformer is the 'frame' decoding, got config.decoding='token'.*make_transformer"):
        WorldTransformer(token)
    with pytest.raises(ValueError, match=r"TokenTransformer is the 'token' decoding, got config.decoding='frame'"):
        TokenTransformer(frame)
    # one trunk: the same parameter names, shapes apart from the start-of-frame slot
    a, b = make_transformer(frame).state_dict(), make_transformer(token).state_dict()
    assert a.keys() - b.keys() == {k for k in a if "grid_conv" in k} and not b.keys() - a.keys()
    assert b["slot_emb.weight"].shape[0] == a["slot_emb.weight"].shape[0] + 1

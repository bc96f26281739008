import json

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from coco_rl.cli import set_options
from coco_rl.models import CheckpointError, CoCoWorldModel, WorldModelConfig, load_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=4)).eval()


def clip(b=2, t=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    px = torch.randint(0, 256, (b, t + 1, 3, 64, 64), dtype=torch.uint8, generator=g)
    return TensorDict(
        pixels=px[:, :-1],
        action=F.one_hot(torch.randint(0, 4, (b, t), generator=g), 4),
        next=TensorDict(pixels=px[:, 1:], batch_size=[b, t]),
        batch_size=[b, t],
    )


def test_forward_on_clip(model):
    td = model(clip())
    assert td["wm", "logits"].shape == (2, 3, 64, 1000)
    assert td["wm", "hidden"].shape == (2, 3, 64, 128)
    assert td["wm", "reward"].shape == (2, 3, 1)
    assert td["wm", "mask"].all()
    assert torch.equal(td["wm", "target"], model.encode(td["next", "pixels"]))
    # precomputed tokens give the same result
    td2 = clip()
    td2["tokens"] = model.encode(td2["pixels"])
    td2["next", "tokens"] = model.encode(td2["next", "pixels"])
    assert torch.allclose(model(td2.exclude("pixels", ("next", "pixels")))["wm", "logits"], td["wm", "logits"])


def test_context_frames_two_masks_first_step():
    cfg = WorldModelConfig.preset("tiny", context_frames=2, horizon=3)
    m = CoCoWorldModel(cfg).eval()
    td = m(clip(t=3))
    assert td["wm", "mask"].tolist() == [[False, True, True]] * 2
    assert (td["wm", "logits"][:, 0] == 0).all()
    with pytest.raises(ValueError, match="shorter than context_frames"):
        m(clip(t=1))


def test_imagine_and_predict_agree(model):
    td = clip()
    ctx = model.encode(td["pixels"][:, :1])
    out = model.imagine(ctx, td["action"])
    assert out["pixels"].shape == (2, 3, 3, 64, 64) and out["pixels"].dtype == torch.uint8
    pred = model.predict(ctx, td["action"], out["tokens"])
    assert torch.equal(pred["logits"].argmax(-1), out["tokens"])
    same = model.imagine(td["pixels"][:, :1], td["action"])  # frames are encoded on the way in
    assert torch.equal(same["tokens"], out["tokens"])


def test_bad_inputs(model):
    td = clip()
    td["action"] = torch.ones(2, 3, 4, dtype=torch.long)
    with pytest.raises(ValueError, match="not one-hot"):
        model(td)
    with pytest.raises(KeyError, match="clip has no .*action"):
        model(clip().exclude("action"))
    with pytest.raises(ValueError, match=r"\[B, T\] clip"):
        model(clip()[:, 0])
    with pytest.raises(ValueError, match="unknown size"):
        WorldModelConfig.preset("huge")
    with pytest.raises(KeyError, match="presets are"):
        WorldModelConfig.preset("tiny", algebra="atari")


def test_continuous_config():
    m = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="bair"))
    assert not m.config.transformer.discrete and m.config.transformer.action_dim == 4
    out = m.imagine(torch.randint(0, 1000, (1, 1, 64)), torch.rand(1, 2, 4) * 2 - 1)
    assert out["tokens"].shape == (1, 2, 64)


def test_checkpoint_roundtrip(tmp_path, model):
    path = save_checkpoint(model, tmp_path / "ckpt", training={"steps": 7, "loss": "coco"})
    loaded = load_checkpoint(path)
    assert loaded.training_metadata == {"steps": 7, "loss": "coco"}
    td = clip(seed=1)
    assert torch.equal(model(td.clone())["wm", "logits"], loaded(td.clone())["wm", "logits"])
    ctx = model.encode(td["pixels"][:, :1])
    assert torch.equal(model.imagine(ctx, td["action"])["tokens"], loaded.imagine(ctx, td["action"])["tokens"])
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]


def test_checkpoint_without_decoding_loads_token_decoded(tmp_path):
    """A config.json written before the decoding field existed describes the token layout
    (the only one then): it loads as such and predicts what the saved model predicted."""
    torch.manual_seed(0)
    old = CoCoWorldModel(set_options(WorldModelConfig.preset("tiny", horizon=2), {"transformer.decoding": "token"})).eval()
    path = save_checkpoint(old, tmp_path / "old")
    cfg = json.loads((path / "config.json").read_text())
    del cfg["model"]["transformer"]["decoding"]
    (path / "config.json").write_text(json.dumps(cfg))
    loaded = load_checkpoint(path)
    assert loaded.config.transformer.decoding == "token"
    td = clip(t=2, seed=2)
    assert torch.equal(old(td.clone())["wm", "logits"], loaded(td.clone())["wm", "logits"])
    # and the new default layout cannot silently take its weights: the slot table differs
    assert WorldModelConfig.preset("tiny", horizon=2).transformer.decoding == "frame"
    with pytest.raises(RuntimeError, match="slot_emb"):
        CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2)).load_state_dict(loaded.state_dict())


def test_checkpoint_errors(tmp_path, model):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="is a file"):
        load_checkpoint(tmp_path / "file")
    path = save_checkpoint(model, tmp_path / "ckpt")
    weights, config = path / "model.safetensors", path / "config.json"
    raw = weights.read_bytes()
    weights.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(path)
    tampered = bytearray(raw)
    tampered[-5] ^= 0x01
    weights.write_bytes(bytes(tampered))
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(path)
    weights.write_bytes(raw)
    meta = json.loads(config.read_text())
    meta["model"]["transformer"]["n_layer"] = 2  # config no longer matches the weights
    config.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="does not match its config"):
        load_checkpoint(path)
    meta["model"]["transformer"]["n_layer"] = 4
    meta["model"]["transformer"]["n_embd"] = 64
    config.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"wrong shapes: transformer\.sof_context: expected \(64,\), got \(128,\)"):
        load_checkpoint(path)
    meta["model"]["colour"] = "red"
    config.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="unknown world-model config fields"):
        load_checkpoint(path)
    config.write_text("{broken")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(path)
    config.unlink()
    with pytest.raises(CheckpointError, match="config missing"):
        load_checkpoint(path)


def slid_window(ctx, imagined, actions, max_frames):
    """The frames the next one is conditioned on, written out from the sliding rule: at most
    ``max_frames - 1`` frames, oldest dropped first (context frames before imagined ones)."""
    frames = torch.cat([ctx, *[x[:, None] for x in imagined]], 1)
    drop = max(0, frames.shape[1] - (max_frames - 1))
    c = max(0, ctx.shape[1] - drop)
    first_action = drop - ctx.shape[1] + c  # index of the action that led to the first imagined frame kept
    window = frames[:, drop:]
    return window[:, :c], actions[:, first_action : first_action + window.shape[1] - c], window[:, c:]


@pytest.mark.parametrize(
    "context_frames, horizon, cache",  # max_frames = context_frames + 3
    [(1, 2, "full"), (2, 2, "full"), (1, 9, "full"), (2, 9, "full"), (2, 2, "frame"), (1, 6, "frame")],
)
def test_imagine_any_horizon_slides_like_the_env(context_frames, horizon, cache):
    from coco_rl.envs import CoCoWorldModelEnv

    torch.manual_seed(0)
    m = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=3, context_frames=context_frames)).double().eval()
    w = m.config.transformer.max_frames
    g = torch.Generator().manual_seed(1)
    px = torch.randint(0, 256, (2, context_frames, 3, 64, 64), dtype=torch.uint8, generator=g)
    actions = F.one_hot(torch.randint(0, 4, (2, horizon), generator=g), 4)
    out = m.imagine(px, actions, cache=cache, decode=False)
    assert out["tokens"].shape == (2, horizon, 64)
    # independent check of every step: teacher forcing on the window the sliding rule gives
    ctx = m.encode(px)
    imagined = list(out["tokens"].unbind(1))
    for t in range(horizon):
        c, fut_actions, fut = slid_window(ctx, imagined[:t], actions, w)
        if c.shape[1] == 0 and m.config.transformer.decoding == "frame":
            # a frame block carries the action that leaves it, so an imagined first frame
            # conditions exactly as a context frame would: the same window, written with C = 1
            c, fut_actions, fut = fut[:, :1], fut_actions[:, 1:], fut[:, 1:]
        pred = m.predict(c, torch.cat([fut_actions, actions[:, t : t + 1]], 1), torch.cat([fut, imagined[t][:, None]], 1))
        assert torch.equal(pred["logits"][:, -1].argmax(-1), imagined[t]), t
        assert torch.allclose(pred["reward"][:, -1], out["reward"][:, t])

    class Scripted:
        t = 0

        def __call__(self, td):
            td["action"] = actions[:, self.t]
            self.t += 1
            return td

    env = CoCoWorldModelEnv(m, use_cache=cache == "full", terminate=False)
    rollout = env.rollout(horizon, Scripted(), tensordict=env.context(px), auto_reset=False)
    assert torch.equal(rollout["next", "tokens"][:, :, -1], out["tokens"])


def test_a_finer_token_grid_gives_four_times_the_tokens():
    """tokenizer.grid=16: 4x4-pixel patches, 256 tokens per frame, the transformer synced to them."""
    model = CoCoWorldModel(set_options(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1), {"tokenizer.grid": 16}))
    frames = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    tokens = model.encode(frames)
    assert tokens.shape == (2, 256) and model.config.transformer.tokens_per_frame == 256
    assert model.decode(tokens).shape == (2, 3, 64, 64)
    with pytest.raises(ValueError, match="not a multiple of grid"):
        set_options(WorldModelConfig.preset("tiny"), {"tokenizer.grid": 12})

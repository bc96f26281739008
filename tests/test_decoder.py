"""Decoder refinement (``coco_rl.training.decoder``): the codes stay, the frames sharpen."""

import pytest
import torch

from coco_rl.models.tokenizer import TokenizerConfig, VideoTokenizer
from coco_rl.training.decoder import refine_decoder, same_encoder, transplant_decoder


def _blocks(n=32, seed=0):
    """Frames of one coloured 16x16 block on black: what a few decoder steps can learn."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.zeros(n, 3, 64, 64, dtype=torch.uint8)
    for i in range(n):
        y, x = (torch.randint(0, 3, (2,), generator=g) * 16).tolist()
        frames[i, :, y:y + 16, x:x + 16] = torch.randint(64, 256, (3, 1, 1), generator=g, dtype=torch.uint8)
    return frames


def _mse(tok, frames):
    with torch.no_grad():
        return float((tok.decode(tok.encode(frames)) - frames.float() / 255).pow(2).mean())


def test_refinement_keeps_codes_and_encoder_and_lowers_the_error():
    torch.manual_seed(0)
    tok = VideoTokenizer(TokenizerConfig.tiny())
    frames = _blocks()
    codes = tok.encode(frames)
    encoder = {k: v.clone() for k, v in tok.encoder.state_dict().items()}
    before = _mse(tok, frames)
    out = refine_decoder(tok, frames, steps=60, lr=3e-3, batch=16, warmup=5, progress=False)
    assert torch.equal(tok.encode(frames), codes)
    assert all(torch.equal(v, encoder[k]) for k, v in tok.encoder.state_dict().items())
    after = _mse(tok, frames)
    # a random decoder draws mid-grey noise (error ~ the frames' own energy); 60 steps must
    # at least halve it on frames this simple
    assert after < 0.5 * before, (before, after)
    assert out["decoder_steps"] == 60 and out["decoder_psnr_train_last"] > out["decoder_psnr_train_first"]
    assert not tok.training and not any(p.requires_grad for p in tok.parameters())


def test_refinement_rejects_bad_input():
    tok = VideoTokenizer(TokenizerConfig.tiny())
    with pytest.raises(ValueError, match="steps"):
        refine_decoder(tok, _blocks(4), steps=0, progress=False)
    with pytest.raises(ValueError, match=r"\[N, 3, H, W\]"):
        refine_decoder(tok, torch.zeros(4, 64, 64, dtype=torch.uint8), steps=1, progress=False)


def test_transplant_needs_the_same_encoder():
    torch.manual_seed(0)
    a = VideoTokenizer(TokenizerConfig.tiny())
    b = VideoTokenizer(TokenizerConfig.tiny())
    b.load_state_dict(a.state_dict())
    refine_decoder(b, _blocks(8), steps=3, batch=4, progress=False)
    assert same_encoder(a, b) and not torch.equal(a.refine[-1].weight, b.refine[-1].weight)
    transplant_decoder(a, b)
    frames = _blocks(4, seed=1)
    assert torch.equal(a.decode(a.encode(frames)), b.decode(b.encode(frames)))
    c = VideoTokenizer(TokenizerConfig.tiny())  # another initialisation: other codes
    assert not same_encoder(a, c)
    with pytest.raises(ValueError, match="encoder"):
        transplant_decoder(c, b)


def test_cli_refines_a_checkpoint_and_hands_its_decoder_on(tmp_path):
    from coco_rl.data.trajectories import make_trajectory, write_trajectories
    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.models.checkpoint import load_checkpoint, save_checkpoint
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "refine_decoder", Path(__file__).resolve().parents[1] / "recipes" / "refine_decoder.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    main = recipe.main

    frames = _blocks(12)
    root = write_trajectories(tmp_path / "d", {"train": [make_trajectory(frames, torch.zeros(11, 4))],
                                               "test": [make_trajectory(_blocks(6, 1), torch.zeros(5, 4))]},
                              source="toy", algebra="metaworld")
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld"))
    save_checkpoint(model, tmp_path / "m")
    refined = main(["--checkpoint", str(tmp_path / "m"), "--data", str(root), "--steps", "4", "--batch", "4",
                    "--out", str(tmp_path / "r"), "--quiet"])
    a, b = load_checkpoint(tmp_path / "m"), load_checkpoint(refined)
    assert torch.equal(a.tokenizer.encode(frames), b.tokenizer.encode(frames))
    assert not torch.equal(a.tokenizer.refine[-1].weight, b.tokenizer.refine[-1].weight)
    sa, sb = a.transformer.state_dict(), b.transformer.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # the transformer is untouched
    # a second model of the same tokenizer takes the refined decoder without training
    moved = main(["--checkpoint", str(tmp_path / "m"), "--decoder-from", str(refined), "--out", str(tmp_path / "t")])
    assert torch.equal(load_checkpoint(moved).tokenizer.refine[-1].weight, b.tokenizer.refine[-1].weight)
    with pytest.raises(SystemExit, match="--data"):
        main(["--checkpoint", str(tmp_path / "m"), "--out", str(tmp_path / "u")])

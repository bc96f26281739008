import pytest
import torch
import torch.nn.functional as F

from coco_rl.models import TokenizerConfig, VideoTokenizer
from coco_rl.models.tokenizer import FSQ


def test_fsq_index_roundtrip_covers_vocab():
    fsq = FSQ((8, 5, 5, 5))
    idx = torch.arange(1000)
    codes = fsq.indices_to_codes(idx)
    assert torch.equal(fsq.codes_to_indices(codes), idx)
    # quantize lands on integer codes within the level ranges, any input
    q = fsq.quantize(torch.randn(4096, 4) * 5)
    assert torch.equal(q, q.round())
    back = fsq.codes_to_indices(q)
    assert back.min() >= 0 and back.max() < 1000
    assert len(back.unique()) > 300  # spread over the codebook


def test_fsq_straight_through_gradient():
    fsq = FSQ((5, 5))
    z = torch.randn(10, 2, requires_grad=True)
    fsq.quantize(z).sum().backward()
    assert z.grad is not None and (z.grad != 0).all()


def test_encode_decode_shapes_and_errors():
    tok = VideoTokenizer(TokenizerConfig.tiny())
    x = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    t = tok.encode(x)
    assert t.shape == (2, 3, 64) and t.dtype == torch.long
    assert torch.equal(tok.encode(x.float() / 255), t)  # uint8 and float agree
    y = tok.decode(t)
    assert y.shape == (2, 3, 3, 64, 64) and y.min() >= 0 and y.max() <= 1
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 64, 64\]"):
        tok.encode(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match="uint8 or float"):
        tok.encode(torch.zeros(1, 3, 64, 64, dtype=torch.long))
    with pytest.raises(ValueError, match="outside"):
        tok.decode(torch.full((1, 64), 1000))
    with pytest.raises(ValueError, match="int64"):
        tok.decode(torch.zeros(1, 63, dtype=torch.long))
    with pytest.raises(ValueError, match="multiple"):
        TokenizerConfig(image_size=64, grid=7)


def test_codebook_usage():
    tok = VideoTokenizer(TokenizerConfig.tiny())
    usage = tok.codebook_usage(torch.tensor([[0, 0, 1, 2]]))
    assert usage["codes_used"] == 3 and usage["usage"] == pytest.approx(3 / 1000)
    assert 2.5 < usage["perplexity"] < 3


def test_tokenizer_learns_minigrid_frames(ssmb_train):
    torch.manual_seed(0)
    tok = VideoTokenizer(TokenizerConfig.tiny())
    frames = ssmb_train.data["pixels"][:32].float() / 255
    opt = torch.optim.AdamW(tok.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        rec, _ = tok(frames)
        loss = F.mse_loss(rec, frames)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first / 5


@pytest.mark.parametrize("res_blocks", [1, 2])
def test_channel_norm_encoder_is_local(res_blocks):
    # each residual block's two 3x3 convolutions reach 2 patches further; nothing else mixes
    # positions under per-position normalisation, so patches farther away keep their latents
    torch.manual_seed(0)
    cfg = TokenizerConfig(channels=16, res_blocks=res_blocks, pixel_channels=8, encoder_norm="channel")
    tok = VideoTokenizer(cfg).double().eval()
    x = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    y = x.clone()
    y[..., :8, :8] = torch.rand(3, 8, 8, dtype=torch.float64)  # patch (0, 0) only
    with torch.no_grad():
        dz = (tok.encoder(x) - tok.encoder(y)).abs().amax(1)[0]  # (8, 8)
    reach = 2 * res_blocks
    far = torch.ones(8, 8, dtype=torch.bool)
    far[: reach + 1, : reach + 1] = False
    assert dz[far].max() == 0 and dz[0, 0] > 0
    # GroupNorm's statistics span the frame: the same edit moves every latent
    group = VideoTokenizer(TokenizerConfig(channels=16, res_blocks=res_blocks, pixel_channels=8)).double().eval()
    with torch.no_grad():
        assert ((group.encoder(x) - group.encoder(y)).abs().amax(1)[0][far] > 0).all()
    with pytest.raises(ValueError, match="encoder_norm"):
        TokenizerConfig(encoder_norm="batch")


def test_per_patch_encoder_keeps_the_tokens_of_unchanged_patches():
    torch.manual_seed(0)
    cfg = TokenizerConfig(channels=16, res_blocks=2, pixel_channels=8, encoder_norm="channel", encoder_kernel=1)
    tok = VideoTokenizer(cfg).double().eval()
    x = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    y = x.clone()
    y[..., 8:16, 16:24] = torch.rand(3, 8, 8, dtype=torch.float64)  # patch (1, 2) only
    with torch.no_grad():
        dz = (tok.encoder(x) - tok.encoder(y)).abs().amax(1)[0]  # (8, 8)
    assert dz[1, 2] > 0 and dz.flatten().gt(0).sum() == 1
    with pytest.raises(ValueError, match="encoder_kernel"):
        TokenizerConfig(encoder_kernel=5)


def test_tokenizer_quality_benchmark_counts_the_final_frames(tmp_path, ssmb_root, ssmb_test):
    """The benchmark trains and scores on every state's frame plus each episode's last
    next frame (the agent on the GOAL tile), as the recipe's tokenizer does."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "tokenizer_quality", Path(__file__).parents[1] / "benchmarks" / "tokenizer_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    figures = bench.main(["--root", str(ssmb_root), "--steps", "2", "--batch", "4",
                          "--grid", str(tmp_path / "grid.png"), "--json", str(tmp_path / "f.json")])
    ends = int(ssmb_test.data["next", "done"].sum())
    assert ends > 0 and figures["held_out_frames"] == len(ssmb_test) + ends
    assert (tmp_path / "grid.png").is_file() and (tmp_path / "f.json").is_file()

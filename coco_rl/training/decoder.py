"""Decoder refinement: fine-tune a trained tokenizer's decoder on its frozen encoder's codes.

The world model predicts codes, and every predicted frame is the decoder's picture of them,
so the decoder's reconstruction error enters every pixel metric and caps delta-form ARC (a
change smaller than that error is lost in it). The encoder fixes the codes; training only the
decoder (and its refining convolutions) leaves every code, so every transformer target and
every trained transformer, as it was, and sharpens the frames. Hence it can follow the
tokenizer phase (``TrainConfig.decoder_steps``) or be applied to a finished world model:

    python -m coco_rl.training.decoder --checkpoint outputs/train_worldmodel/checkpoint \\
        --data data/metaworld_explore50 --steps 3000 --out outputs/refined/checkpoint

Studies whose models share one tokenizer refine it once and hand the decoder on
(``--decoder-from``, checked to come from the same encoder), so that their models stay paired.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Callable, Iterable

import torch
from tensordict import TensorDict
from torch import nn
from tqdm.auto import tqdm

from ..models.tokenizer import VideoTokenizer
from ..objectives import TokenizerLoss

__all__ = ["decoder_parameters", "refine_decoder", "transplant_decoder", "same_encoder"]


def decoder_parameters(tokenizer: VideoTokenizer) -> list[nn.Parameter]:
    """The parameters that draw a frame from codes: the decoder and its refining convolutions."""
    return [*tokenizer.decoder.parameters(), *tokenizer.refine.parameters()]


def refine_decoder(tokenizer: VideoTokenizer, frames: torch.Tensor, steps: int, *, lr: float = 1e-3,
                   batch: int = 64, warmup: int = 100, seed: int = 0, device: torch.device | str | None = None,
                   average_gradients: Callable[[Iterable[nn.Parameter]], None] | None = None,
                   progress: bool = True) -> dict:
    """Train ``tokenizer``'s decoder for ``steps`` on ``frames`` ``[N, 3, H, W]`` (uint8 or float)
    with the tokenizer's own loss (:class:`~coco_rl.objectives.TokenizerLoss`), the encoder
    frozen: AdamW, linear warm-up then cosine decay from ``lr``. ``average_gradients`` is called
    on the decoder's parameters before each step (data-parallel training). The tokenizer is
    left in eval mode with no parameter requiring grad. Returns the steps, the seconds and the
    training PSNR of the first and the last batch.

    Examples:
        >>> import torch
        >>> from coco_rl.models.tokenizer import TokenizerConfig, VideoTokenizer
        >>> tok = VideoTokenizer(TokenizerConfig.tiny())
        >>> frames = torch.randint(0, 256, (16, 3, 64, 64), dtype=torch.uint8)
        >>> before = tok.encode(frames)
        >>> out = refine_decoder(tok, frames, steps=2, batch=4, progress=False)
        >>> torch.equal(tok.encode(frames), before), out["decoder_steps"]   # the codes stay
        (True, 2)
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if frames.ndim != 4 or frames.shape[1] != 3 or len(frames) == 0:
        raise ValueError(f"frames must be [N, 3, H, W] with N >= 1, got shape {tuple(frames.shape)}")
    device = torch.device(device) if device is not None else next(tokenizer.parameters()).device
    params = decoder_parameters(tokenizer)
    for p in tokenizer.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    tokenizer.train()
    tokenizer.encoder.eval()  # frozen, norms and all: the codes must not move
    loss_fn = TokenizerLoss(tokenizer)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    gen = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    first = last = None
    for step in tqdm(range(steps), desc="decoder", disable=not progress):
        scale = min(1.0, (step + 1) / max(warmup, 1)) * 0.5 * (1 + math.cos(math.pi * step / steps))
        for g in opt.param_groups:
            g["lr"] = lr * scale
        idx = torch.randint(0, len(frames), (batch,), generator=gen)
        out = loss_fn(TensorDict(pixels=frames[idx].to(device), batch_size=[batch]))
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if average_gradients is not None:
            average_gradients(params)
        opt.step()
        if step == 0:
            first = out["psnr"]
        last = out["psnr"]
    for p in params:
        p.requires_grad_(False)
    tokenizer.eval()
    return {"decoder_steps": steps, "decoder_seconds": time.perf_counter() - start,
            "decoder_psnr_train_first": float(first), "decoder_psnr_train_last": float(last)}


def same_encoder(a: VideoTokenizer, b: VideoTokenizer) -> bool:
    """Whether two tokenizers share their configuration and encoder weights (so their codes)."""
    if a.config != b.config:
        return False
    sa, sb = a.encoder.state_dict(), b.encoder.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def transplant_decoder(target: VideoTokenizer, source: VideoTokenizer) -> None:
    """Copy ``source``'s decoder into ``target``; both must share their encoder (:func:`same_encoder`),
    or the decoder would draw another tokenizer's codes."""
    if not same_encoder(target, source):
        raise ValueError("the two tokenizers differ in configuration or encoder weights: a decoder only fits "
                         "the codes of the encoder it was trained with")
    target.decoder.load_state_dict(source.decoder.state_dict())
    target.refine.load_state_dict(source.refine.state_dict())


def main(argv=None) -> Path:
    from ..data.trajectories import TrajectoryDataset
    from ..evaluation.delta import tokenizer_ceiling
    from ..models.checkpoint import load_checkpoint, save_checkpoint
    from .trainer import tokenizer_frames

    parser = argparse.ArgumentParser(prog="python -m coco_rl.training.decoder",
                                     description="Refine a world-model checkpoint's decoder on its frozen codes.")
    parser.add_argument("--checkpoint", required=True, help="world-model checkpoint folder")
    parser.add_argument("--out", required=True, help="where the refined checkpoint is written")
    parser.add_argument("--data", default=None, help="trajectory dataset whose train frames it trains on")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--decoder-from", default=None,
                        help="take the decoder of this checkpoint (same encoder) instead of training one")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint, device=args.device)
    info: dict = {"from": args.checkpoint}
    if args.decoder_from:
        transplant_decoder(model.tokenizer, load_checkpoint(args.decoder_from, device=args.device).tokenizer)
        info["decoder_from"] = args.decoder_from
    else:
        if args.data is None:
            raise SystemExit("--data is needed to train the decoder (or pass --decoder-from)")
        train = TrajectoryDataset(args.data, "train")
        info.update(refine_decoder(model.tokenizer, tokenizer_frames(train.data), args.steps, lr=args.lr,
                                   batch=args.batch, seed=args.seed, device=args.device, progress=not args.quiet))
        info["data"] = args.data
        test = TrajectoryDataset(args.data, "test")
        if len(test.clips(4)):
            info["ceiling"] = tokenizer_ceiling(model.tokenizer, test, horizon=4)
            print(f"tokenizer on {args.data}/test: {info['ceiling']}")
    out = save_checkpoint(model, args.out, training={"phase": "decoder refinement", **info})
    print(f"refined checkpoint: {out}")
    return out


if __name__ == "__main__":
    main()

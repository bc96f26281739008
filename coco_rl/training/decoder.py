"""Decoder refinement: fine-tune a trained tokenizer's decoder on its frozen encoder's codes.

The world model predicts codes, and every predicted frame is the decoder's picture of them,
so the decoder's reconstruction error enters every pixel metric and caps delta-form ARC (a
change smaller than that error is lost in it). The encoder fixes the codes; training only the
decoder (and its refining convolutions) leaves every code, so every transformer target and
every trained transformer, as it was, and sharpens the frames. Hence it can follow the
tokenizer phase (``TrainConfig.tokenizer.decoder_steps``) or be applied to a finished world model
(``recipes/refine_decoder.py``). Studies whose models share one tokenizer refine it once and
hand the decoder on (:func:`transplant_decoder`, checked to come from the same encoder), so
that their models stay paired.
"""

from __future__ import annotations

import functools
import time

import torch
from torch import nn
from tqdm.auto import tqdm

from ..models.tokenizer import VideoTokenizer
from ..objectives import TokenizerLoss
from ..optim import GradientAverage, TokenizerUpdater, ramped_cosine

__all__ = ["decoder_parameters", "refine_decoder", "transplant_decoder", "same_encoder"]


def decoder_parameters(tokenizer: VideoTokenizer) -> list[nn.Parameter]:
    """The parameters that draw a frame from codes: the decoder and its refining convolutions."""
    return [*tokenizer.decoder.parameters(), *tokenizer.refine.parameters()]


def refine_decoder(tokenizer: VideoTokenizer, frames: torch.Tensor, steps: int, *, lr: float = 1e-3,
                   batch: int = 64, warmup: int = 100, seed: int = 0, average_gradients: GradientAverage | None = None,
                   progress: bool = True) -> dict:
    """Train ``tokenizer``'s decoder for ``steps`` on ``frames`` ``[N, 3, H, W]`` (uint8 or float)
    with the tokenizer's own loss (:class:`~coco_rl.objectives.TokenizerLoss`), the encoder
    frozen: :class:`~coco_rl.optim.TokenizerUpdater` on the decoder's parameters, its rate
    :func:`~coco_rl.optim.ramped_cosine` from ``lr``, batches drawn with a generator seeded
    ``seed`` and moved to the tokenizer's device. ``average_gradients`` is called on the
    decoder's parameters before each step (data-parallel training). The tokenizer is left in
    eval mode with no parameter requiring grad. Returns the steps, the seconds and the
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
    params = decoder_parameters(tokenizer)
    for p in tokenizer.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    tokenizer.train()
    tokenizer.encoder.eval()  # frozen, norms and all: the codes must not move
    schedule = functools.partial(ramped_cosine, total=steps, peak=lr, warmup=warmup)
    updater = TokenizerUpdater(TokenizerLoss(tokenizer), params, lr=lr, schedule=schedule,
                               average_gradients=average_gradients)
    gen = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    first = last = None
    for step in tqdm(range(steps), desc="decoder", disable=not progress):
        out = updater.update_frames(frames, batch, gen)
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

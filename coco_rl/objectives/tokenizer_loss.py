"""Tokenizer training objective: pixel reconstruction through the quantiser.

FSQ needs no commitment or codebook term (its codebook is fixed). The loss is MSE plus a
weighted L1 on the reconstruction, plus a **worst-tile** term: the mean squared error of
the ``top_tiles`` worst-reconstructed token tiles of each frame.

Why the worst-tile term: in Mini-SSMB the agent, whose orientation is what the actions
change, covers one tile in 64. Under a plain pixel loss its four orientations give
nearly the same encoder output and fall into one FSQ code (measured: one code for all
four directions after 1,200 steps, held-out PSNR 33.9 dB, agent drawn as a blob), which
makes rotations unlearnable downstream. Weighting the worst tiles separates them (four
codes, 44.7 dB after 1,000 steps; ``benchmarks/tokenizer_quality.py``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.models import TokenizerConfig, VideoTokenizer
    >>> from coco_rl.objectives import TokenizerLoss
    >>> loss = TokenizerLoss(VideoTokenizer(TokenizerConfig.tiny()))
    >>> out = loss(TensorDict(pixels=torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8), batch_size=[4]))
    >>> sorted(out.keys())
    ['loss_l1', 'loss_mse', 'loss_tile', 'psnr']
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from ..frames import to_float
from ..models.tokenizer import VideoTokenizer

__all__ = ["TokenizerLoss"]


class TokenizerLoss(LossModule):
    """``loss_mse + l1_weight * loss_l1 + tile_weight * loss_tile`` on frames of any leading shape.

    Args:
        tokenizer: the :class:`~coco_rl.models.VideoTokenizer` to train.
        l1_weight: weight of the L1 term.
        tile_weight: weight of the worst-tile term (0 disables it).
        top_tiles: how many of each frame's worst tiles the term averages.
    """

    @dataclass
    class _AcceptedKeys:
        """Attributes:
        pixels: the frames to reconstruct (uint8 or float in [0, 1])."""

        pixels: NestedKey = "pixels"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, tokenizer: VideoTokenizer, l1_weight: float = 0.1, tile_weight: float = 1.0, top_tiles: int = 2):
        super().__init__()
        self.tokenizer = tokenizer
        self.l1_weight = l1_weight
        self.tile_weight = tile_weight
        self.top_tiles = top_tiles

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        pixels = tensordict.get(self.tensor_keys.pixels, None)
        if pixels is None:
            raise KeyError(f"TokenizerLoss: no {self.tensor_keys.pixels!r} in the batch")
        x = to_float(pixels.reshape(-1, *pixels.shape[-3:])).to(self.tokenizer._dtype)
        rec, _ = self.tokenizer(x)
        mse = F.mse_loss(rec, x)
        p = self.tokenizer.patch
        tile_mse = F.avg_pool2d((rec - x).pow(2).mean(1, keepdim=True), p).flatten(1)  # (B, h*w)
        worst = tile_mse.topk(min(self.top_tiles, tile_mse.shape[1]), dim=1).values.mean()
        return TensorDict(
            loss_mse=mse,
            loss_l1=self.l1_weight * F.l1_loss(rec, x),
            loss_tile=self.tile_weight * worst,
            psnr=(10 * torch.log10(1 / mse.detach().clamp_min(1e-10))),
            batch_size=[],
        )

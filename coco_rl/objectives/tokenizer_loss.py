"""Tokenizer training objective: pixel reconstruction through the quantiser.

FSQ needs no commitment or codebook term (its codebook is fixed), so the loss is MSE
plus a weighted L1 on the reconstruction, the L1 keeping flat regions exact.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.models import TokenizerConfig, VideoTokenizer
    >>> from coco_rl.objectives import TokenizerLoss
    >>> loss = TokenizerLoss(VideoTokenizer(TokenizerConfig.tiny()))
    >>> out = loss(TensorDict(pixels=torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8), batch_size=[4]))
    >>> sorted(out.keys())
    ['loss_l1', 'loss_mse', 'psnr']
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from ..models.tokenizer import VideoTokenizer, frames_to_float

__all__ = ["TokenizerLoss"]


class TokenizerLoss(LossModule):
    """``loss_mse + l1_weight * loss_l1`` on frames of any leading shape.

    Args:
        tokenizer: the :class:`~coco_rl.models.VideoTokenizer` to train.
        l1_weight: weight of the L1 term.
    """

    @dataclass
    class _AcceptedKeys:
        """Attributes:
        pixels: the frames to reconstruct (uint8 or float in [0, 1])."""

        pixels: NestedKey = "pixels"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, tokenizer: VideoTokenizer, l1_weight: float = 0.1):
        super().__init__()
        self.tokenizer = tokenizer
        self.l1_weight = l1_weight

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        pixels = tensordict.get(self.tensor_keys.pixels, None)
        if pixels is None:
            raise KeyError(f"TokenizerLoss: no {self.tensor_keys.pixels!r} in the batch")
        x = frames_to_float(pixels.reshape(-1, *pixels.shape[-3:])).to(self.tokenizer._dtype)
        rec, _ = self.tokenizer(x)
        mse = F.mse_loss(rec, x)
        return TensorDict(
            loss_mse=mse,
            loss_l1=self.l1_weight * F.l1_loss(rec, x),
            psnr=(10 * torch.log10(1 / mse.detach().clamp_min(1e-10))),
            batch_size=[],
        )

"""Intra-frame refinement: the tokens of one predicted frame conditioned on each other.

Frame decoding predicts the ``N`` tokens of a frame in one pass, each from the past alone,
so two slots that must agree (the cell an agent leaves and the cell it enters, the links of
an arm) are decided independently, and the product of two likely marginals can be a frame
nobody has seen (an agent that left its cell and arrived nowhere). The refiner is a small
masked-token model over one frame (MaskGIT's decoding, on top of a causal trunk): it reads
the trunk's states for the frame ``h [B, N, D]`` and the frame's tokens with some slots
masked, and predicts every slot, each attending to all the others (bidirectional attention
within the frame, the trunk's block with its grid convolution).

Generation (``TransformerTrunk.refined``), with ``p(.)`` the probability of a slot's pick:

1. the trunk's pick ``z`` of every slot; the slots with ``p >= refine_threshold`` are committed;
2. ``refine_passes`` times: the refiner predicts the uncommitted slots from ``h`` and the
   committed ones (the others masked), and commits those it picks with ``p >= threshold``;
   the last pass commits every slot.

So the slots the trunk is unsure of are decided last, each seeing what the confident ones
became, and a slot that would otherwise pick "the agent left" sees a frame in which no
agent arrived. The trunk runs once per frame (its KV cache, shared planner prefixes and
windows are untouched); a pass costs ``refine_layers`` blocks over the ``N`` slots of one
frame, and passes stop once every slot of every row is committed.

Training. A share ``r ~ U(0, 1)`` of each true future frame's slots (drawn per frame, at
least one) is masked, and the refiner's cross-entropy on the masked slots joins the trunk's
(``refined_logits`` and ``refine_mask`` beside ``logits`` in the transformer's output, in
training mode only).

Written here rather than taken from a library: MaskGIT-style decoders exist in
image-generation code bases, not as a module that reads a causal world model's per-slot
states; this one is a block stack, an embedding with a mask token and a linear map.

Examples:
    >>> import torch
    >>> from coco_rl.models.transformer import TransformerConfig
    >>> from coco_rl.models.refine import FrameRefiner
    >>> cfg = TransformerConfig.tiny(vocab_size=50, tokens_per_frame=16, refine_layers=1)
    >>> refiner = FrameRefiner(cfg)
    >>> h, frame = torch.randn(2, 3, 16, 128), torch.randint(0, 50, (2, 3, 16))     # (B, K, N, D), (B, K, N)
    >>> masked = refiner.mask_share(frame)                                          # (B, K, N) bool
    >>> refiner(h, frame.masked_fill(masked, refiner.mask_token)).shape             # (B, K, N, V)
    torch.Size([2, 3, 16, 50])
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from .blocks import Block

if TYPE_CHECKING:
    from .transformer import TransformerConfig

__all__ = ["FrameRefiner"]


class FrameRefiner(nn.Module):
    """``refiner(h, tokens)``: trunk states ``[..., N, D]`` and a frame's tokens ``[..., N]``,
    ``mask_token`` where unknown -> logits ``[..., N, V]`` (see the module docstring)."""

    def __init__(self, config: "TransformerConfig"):
        super().__init__()
        d, v = config.n_embd, config.vocab_size
        self.tokens_per_frame = config.tokens_per_frame
        self.mask_token = v
        self.token_emb = nn.Embedding(v + 1, d)  # the codebook and the mask
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.refine_layers))
        self.ln_f = nn.LayerNorm(d, bias=config.bias)
        self.lm_head = nn.Linear(d, v, bias=False)

    def forward(self, hidden: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        n, d = hidden.shape[-2:]
        if tokens.shape != hidden.shape[:-1] or n != self.tokens_per_frame:
            raise ValueError(f"refiner: tokens {tuple(tokens.shape)} must be hidden {tuple(hidden.shape)} "
                             f"without its last dim, with N={self.tokens_per_frame} slots")
        x = (hidden + self.token_emb(tokens)).reshape(-1, n, d)  # (B*K, N, D): one frame per row
        for block in self.blocks:
            x = block(x, None, 0, None)  # no cache, no mask: every slot sees its whole frame
        return self.lm_head(self.ln_f(x)).view(*tokens.shape, -1)

    @staticmethod
    def mask_share(frame: torch.Tensor) -> torch.Tensor:
        """Training's mask of ``frame [..., N]``: a share ``r ~ U(0, 1)`` of each frame's slots,
        at least one (global RNG) -> bool ``[..., N]``."""
        rate = torch.rand(*frame.shape[:-1], 1, device=frame.device)  # (..., 1): one share per frame
        u = torch.rand(frame.shape, device=frame.device)
        return (u < rate) | (u == u.min(-1, keepdim=True).values)

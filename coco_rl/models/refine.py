"""Intra-frame refinement: the tokens of one predicted frame conditioned on each other.

Frame decoding predicts the ``N`` tokens of a frame in one pass, each from the past alone,
so two slots that must agree (the cell an agent leaves and the cell it enters, the links of
an arm) are decided independently, and the product of two likely marginals can be a frame
nobody has seen (an agent that left its cell and arrived nowhere). The refiner reads the
trunk's states for the frame ``h [B, N, D]`` together with a draft of the frame's tokens
``z [B, N]`` and predicts every token again, each slot attending to all the others'
draft tokens (bidirectional attention within the frame, the trunk's block with its grid
convolution):

    z^0 = pick(lm_head(h));   z^(p+1) = pick(refiner(h, z^p)),  p = 0 .. passes - 1

The trunk runs once per frame (its KV cache, shared planner prefixes and windows are
untouched); each pass costs ``refine_layers`` blocks over the ``N`` slots of one frame.

Training. The refiner learns to turn a wrong draft into the true frame: the draft is the
true frame with a share ``r ~ U(0, 1)`` of its slots (drawn per frame) replaced, each by
either a sample of the trunk's own distribution for that slot (the errors the trunk makes)
or the token the slot held in the frame before (the error "nothing happened here", which
in a frame where the agent moves leaves an agent that arrived nowhere, or two agents). Its
cross-entropy against the true frame joins the trunk's (``refined_logits`` beside
``logits`` in the transformer's output). In eval mode the teacher-forced draft is the
trunk's greedy pick, as in generation.

Written here rather than taken from a library: MaskGIT-style refinement exists in
image-generation code bases, not as a module that reads a causal trunk's per-slot states
and a draft; this one is a block stack and two linear maps.

Examples:
    >>> import torch
    >>> from coco_rl.models.transformer import TransformerConfig
    >>> from coco_rl.models.refine import FrameRefiner
    >>> cfg = TransformerConfig.tiny(vocab_size=50, tokens_per_frame=16, refine_layers=1)
    >>> refiner = FrameRefiner(cfg)
    >>> h, draft = torch.randn(2, 3, 16, 128), torch.randint(0, 50, (2, 3, 16))   # (B, K, N, D), (B, K, N)
    >>> refiner(h, draft).shape                                                     # (B, K, N, V)
    torch.Size([2, 3, 16, 50])
    >>> refiner.corrupt(draft, torch.randn(2, 3, 16, 50), draft.roll(1, -1)).shape
    torch.Size([2, 3, 16])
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
    """``refiner(h, draft)``: trunk states ``[..., N, D]`` and draft tokens ``[..., N]`` ->
    logits ``[..., N, V]`` (see the module docstring)."""

    def __init__(self, config: "TransformerConfig"):
        super().__init__()
        d, v = config.n_embd, config.vocab_size
        self.tokens_per_frame = config.tokens_per_frame
        self.draft_emb = nn.Embedding(v, d)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.refine_layers))
        self.ln_f = nn.LayerNorm(d, bias=config.bias)
        self.lm_head = nn.Linear(d, v, bias=False)

    def forward(self, hidden: torch.Tensor, draft: torch.Tensor) -> torch.Tensor:
        n, d = hidden.shape[-2:]
        if draft.shape != hidden.shape[:-1] or n != self.tokens_per_frame:
            raise ValueError(f"refiner: draft {tuple(draft.shape)} must be hidden {tuple(hidden.shape)} "
                             f"without its last dim, with N={self.tokens_per_frame} slots")
        x = (hidden + self.draft_emb(draft)).reshape(-1, n, d)  # (B*K, N, D): one frame per row
        for block in self.blocks:
            x = block(x, None, 0, None)  # no cache, no mask: every slot sees its whole frame
        return self.lm_head(self.ln_f(x)).view(*draft.shape, -1)

    @torch.no_grad()
    def corrupt(self, target: torch.Tensor, logits: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """A training draft of ``target [..., N]``: a share ``r ~ U(0, 1)`` of each frame's
        slots replaced, half by samples of the trunk's ``logits [..., N, V]``, half by the
        slot's token in the frame before, ``previous [..., N]`` (global RNG)."""
        rate = torch.rand(*target.shape[:-1], 1, device=target.device)  # (..., 1): one share per frame
        u = torch.rand(target.shape, device=target.device)
        draft = torch.where((u >= rate / 2) & (u < rate), previous, target)
        sample = u < rate / 2
        # a softmax and a draw over the vocabulary only where a sample goes (a quarter of the slots)
        probs = logits[sample].float().softmax(-1)  # (S, V)
        draft[sample] = torch.multinomial(probs, 1).squeeze(-1) if len(probs) else draft[sample]
        return draft

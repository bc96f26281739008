"""Action-conditioned causal transformer over frame tokens, with a cross-frame KV cache.

Two sequence layouts (``TransformerConfig.decoding``), ``N`` tokens per frame:

``"frame"`` (the default): one block of ``N`` slots per frame, every slot of frame ``f``
carrying the condition of the transition that leaves it (the embedding of ``a_f``, or a
learned "no action" vector for a context frame followed by another context frame)::

    [z_0,0 .. z_0,N-1 | c_0] ... [z_f,0 .. z_f,N-1 | sof + emb(a_f)]  ->  z_f+1,0 .. z_f+1,N-1

Attention is block-causal (a slot sees its own frame and every earlier one) and the output
at ``z_f,j`` predicts ``z_f+1,j``: a whole future frame comes out of **one** forward pass
of ``N`` positions instead of ``N`` sequential ones (parallel decoding; on Mini-SSMB a frame
differs from the one before in at most two tiles). The ``N`` hidden states that predict a
frame are aligned with its token grid (ASC2 flips them along the width); the reward and
termination heads read their mean (the transition ``s_f, a_f -> s_f+1``).

``"token"`` (one token per pass, as iVideoGPT generates): a start-of-frame slot and ``N``
token slots per frame, causal token by token; the same-factorisation reference of the
imagination benchmark (:class:`~coco_rl.models.token_transformer.TokenTransformer`).

:func:`make_transformer` builds the class a config's ``decoding`` names; both share the
embeddings, blocks, heads, readouts and generation of
:class:`~coco_rl.models.trunk.TransformerTrunk`, and their parameters have the same names.

Continuous actions go through a zero-initialised linear map (an untrained action pathway
starts neutral), discrete ones through ``nn.Embedding``. Positions are factorised: a
frame-index embedding plus an in-frame slot embedding.

Examples:
    >>> import torch
    >>> from coco_rl.models.transformer import TransformerConfig, WorldTransformer
    >>> cfg = TransformerConfig.tiny(vocab_size=1000, tokens_per_frame=16, action_dim=4, discrete=True)
    >>> net = WorldTransformer(cfg)
    >>> ctx = torch.randint(0, 1000, (2, 1, 16))      # (B, C, N)
    >>> fut = torch.randint(0, 1000, (2, 3, 16))      # (B, K, N)
    >>> act = torch.nn.functional.one_hot(torch.randint(0, 4, (2, 3)), 4)
    >>> out = net(ctx, act, fut)
    >>> out["logits"].shape, out["hidden"].shape, out["reward"].shape
    (torch.Size([2, 3, 16, 1000]), torch.Size([2, 3, 16, 128]), torch.Size([2, 3, 1]))
    >>> gen = net.generate(ctx, act)                  # greedy, one pass per frame, KV cache
    >>> gen["tokens"].shape
    torch.Size([2, 3, 16])
    >>> type(make_transformer(TransformerConfig.tiny(vocab_size=1000, tokens_per_frame=16, decoding="token"))).__name__
    'TokenTransformer'
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .blocks import KVCache
from .token_transformer import TokenTransformer
from .trunk import READOUTS, Pick, TransformerTrunk

__all__ = ["TransformerConfig", "WorldTransformer", "TokenTransformer", "make_transformer", "KVCache", "READOUTS"]


@dataclass
class TransformerConfig:
    """Transformer architecture and sequence limits."""

    vocab_size: int = 1000
    """Tokenizer codebook size."""
    tokens_per_frame: int = 64
    """``N = h * w``."""
    action_dim: int = 4
    """Discrete: number of actions; continuous: action dims."""
    discrete: bool = True
    """Discrete (one-hot) or continuous actions."""
    max_frames: int = 12
    """Longest sequence in frames (context + future)."""
    n_layer: int = 4
    n_head: int = 4
    n_embd: int = 128
    dropout: float = 0.0
    bias: bool = False
    """Biases in linear layers and layer norms."""
    decoding: str = "frame"
    """``"frame"``: a whole future frame per forward pass (block-causal); ``"token"``: one token per pass."""
    grid_conv: bool = True
    """Frame decoding: a depthwise 3x3 convolution over each frame's token grid inside every MLP."""
    code_levels: tuple[int, ...] = ()
    """The tokenizer's FSQ levels (synced by ``WorldModelConfig``); needed by ``readout="mean"``."""
    detach_heads: bool = False
    """The reward and termination heads read the trunk's features under stop-gradient, so their
    losses never reach the trunk. On raw MetaWorld rewards (up to 40 a step) the reward MSE's
    gradient is ~60x the token cross-entropy's, and with the step's gradient clipped to norm 1
    the dynamics get a few percent of every update (docs/evaluation.md)."""
    reward_head: str = "linear"
    """``"linear"``: the reward is a linear map of the frame's mean hidden state; ``"slots"``
    (frame decoding): an MLP over every slot's hidden state, each projected to 8 dims first,
    so the reward can depend on *where* things are (MetaWorld's dense reward is a function of
    the hand, object and goal positions, which the mean pools away)."""
    readout: str = "argmax"
    """Greedy decoding's pick of a slot's code: ``"argmax"`` (the most likely code) or
    ``"mean"`` (each FSQ digit's expectation under the softmax, rounded to its level: the
    readout that matches ``loss.lambda_pix``'s regression, where the most likely code can stay the
    current one while the mass moves to its neighbours). Sampling ignores it."""
    copy_logit: float = 0.0
    """Frame decoding: the starting value of a learned bonus on the logit of the token the slot
    holds now (0: none). Where most of a frame stays but its tokens flicker, a model must
    otherwise learn to copy before it can learn what the action moves."""
    refine_layers: int = 0
    """Frame decoding: blocks of the intra-frame refiner (:mod:`coco_rl.models.refine`; 0: none),
    a masked-token model over one frame that decides the slots the trunk is unsure of last,
    each seeing what the others became."""
    refine_passes: int = 2
    """Refiner passes per generated frame at most (the last commits every slot)."""
    refine_threshold: float = 0.9
    """A slot is committed once its pick has at least this probability (trunk or refiner)."""

    @classmethod
    def tiny(cls, **kw) -> "TransformerConfig":
        """About 1M parameters: CPU training and tests."""
        return cls(**{"n_layer": 4, "n_head": 4, "n_embd": 128, **kw})

    @classmethod
    def small(cls, **kw) -> "TransformerConfig":
        """About 5M parameters: longer CPU runs."""
        return cls(**{"n_layer": 6, "n_head": 8, "n_embd": 256, **kw})

    @classmethod
    def medium(cls, **kw) -> "TransformerConfig":
        return cls(**{"n_layer": 8, "n_head": 8, "n_embd": 512, **kw})

    @classmethod
    def ivideogpt(cls, **kw) -> "TransformerConfig":
        """iVideoGPT's transformer size: 12 layers, width 768, 12 heads (GPU)."""
        return cls(**{"n_layer": 12, "n_head": 12, "n_embd": 768, **kw})

    def __post_init__(self):
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd {self.n_embd} must be divisible by n_head {self.n_head}")
        if self.decoding not in ("frame", "token"):
            raise ValueError(f"decoding must be 'frame' or 'token', got {self.decoding!r}")
        self.code_levels = tuple(int(x) for x in self.code_levels)
        if self.reward_head not in ("linear", "slots"):
            raise ValueError(f"reward_head must be 'linear' or 'slots', got {self.reward_head!r}")
        if self.reward_head == "slots" and self.decoding != "frame":
            raise ValueError("reward_head='slots' reads a whole frame's slots: it needs frame decoding, "
                             f"got decoding={self.decoding!r}")
        if self.readout not in READOUTS:
            raise ValueError(f"readout must be 'argmax' or 'mean', got {self.readout!r}")
        if self.copy_logit < 0 or (self.copy_logit > 0 and self.decoding != "frame"):
            raise ValueError(f"copy_logit={self.copy_logit} needs frame decoding and a value >= 0 "
                             f"(decoding={self.decoding!r})")
        if not 0.0 < self.refine_threshold <= 1.0:
            raise ValueError(f"refine_threshold={self.refine_threshold} must be in (0, 1]")
        if self.refine_layers < 0 or self.refine_passes < 1 or (self.refine_layers > 0 and self.decoding != "frame"):
            raise ValueError(f"refine_layers={self.refine_layers} (>= 0) and refine_passes={self.refine_passes} (>= 1); "
                             f"the refiner needs frame decoding (decoding={self.decoding!r})")
        if self.uses_grid_conv and math.isqrt(self.tokens_per_frame) ** 2 != self.tokens_per_frame:
            raise ValueError(f"grid_conv needs a square token grid, got tokens_per_frame={self.tokens_per_frame}")

    @property
    def uses_grid_conv(self) -> bool:
        """The grid convolution exists only under frame decoding (a token's own frame is its past there)."""
        return self.grid_conv and self.decoding == "frame"

    @property
    def frame_len(self) -> int:
        """Sequence positions per frame: ``N`` (frame decoding) or ``N + 1`` (a start-of-frame slot)."""
        return self.tokens_per_frame + (self.decoding == "token")

    @property
    def block_size(self) -> int:
        return self.max_frames * self.frame_len


def make_transformer(config: TransformerConfig) -> TransformerTrunk:
    """The world transformer of ``config.decoding``: :class:`WorldTransformer` (``"frame"``)
    or :class:`~coco_rl.models.token_transformer.TokenTransformer` (``"token"``)."""
    return WorldTransformer(config) if config.decoding == "frame" else TokenTransformer(config)


class WorldTransformer(TransformerTrunk):
    """The world transformer under frame decoding (``TransformerConfig.decoding="frame"``, the
    default): a whole future frame per forward pass."""

    decoding = "frame"

    @property
    def _group(self) -> int:
        return self.config.tokens_per_frame  # a frame block sees itself whole

    # ------------------------------------------------------------- embeddings
    def _blocks(self, tokens: torch.Tensor, index: torch.Tensor, leave: torch.Tensor, has_action: torch.Tensor) -> torch.Tensor:
        """Frame-decoding blocks ``[B, F * N, D]``: tokens ``[B, F, N]`` at frame positions
        ``index [B, F]``, each frame carrying ``leave [B, F, D]`` (the embedding of the action
        that leaves it) where ``has_action [B, F]``, the no-action vector elsewhere. One
        function for teacher forcing, windows and cached steps, so a frame always gets
        bit-identical embeddings."""
        n = tokens.shape[-1]
        cond = torch.where(has_action[..., None], self.sof_future + leave, self.sof_context)  # (B, F, D)
        x = self.tok_emb(tokens) + (self.frame_emb(index)[:, :, None] + self.slot_emb.weight[None, None, :n])
        return (x + cond[:, :, None]).flatten(1, 2)

    def _window_blocks(
        self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Blocks of a left-padded window (see :meth:`embed_window`) whose last frame leaves
        under ``action [B, A]``, and the key mask ``[B, F * N]`` (``None``: no row padded)."""
        b, f, n = tokens.shape
        index = torch.arange(f, device=tokens.device)[None, :] - (f - frames)[:, None]  # (B, F)
        real = index >= 0
        index = index.clamp_min(0)
        leave = torch.cat([actions[:, 1:], action.to(actions.dtype)[:, None]], 1)  # the action leaving each frame
        # a frame followed by a context frame has no action; the last frame leaves under `action`
        has_action = torch.cat([index[:, 1:] >= context[:, None], real.new_ones(b, 1)], 1)
        x = self._blocks(tokens, index, self.embed_actions(leave), has_action)
        if bool(real.all()):
            return x, None
        return x, real[:, :, None].expand(b, f, n).flatten(1)

    # ---------------------------------------------------------------- layout
    def _teacher_forced(self, context, actions, future):
        b, c, n = context.shape
        k = future.shape[1]
        if c < 1:
            raise ValueError("frame decoding needs at least one context frame: its block predicts the first future frame")
        if c + k > self.config.max_frames:  # the same contract as token decoding
            raise ValueError(f"{c} context + {k} future frames exceed max_frames={self.config.max_frames}")
        frames = torch.cat([context, future[:, :-1]], 1)  # (B, F, N): the last frame is only a target
        f = c + k - 1
        index = torch.arange(f, device=context.device).expand(b, f)
        d = self.config.n_embd
        leave = torch.cat([self.tok_emb.weight.new_zeros(b, c - 1, d), self.embed_actions(actions)], 1)  # (B, F, D)
        has_action = (index >= c - 1)
        h = self._run(self._blocks(frames, index, leave, has_action)).view(b, f, n, -1)[:, c - 1 :]
        # (B, K, N, D): block f predicts frame f + 1 slot by slot, over the tokens its slots hold
        return h, h.mean(2), frames[:, c - 1 :]

    def _next_frame(self, h: torch.Tensor, current: torch.Tensor, pick: Pick):
        """The last block's outputs ``h [B, N, D]`` over the frame ``current [B, N]`` -> the
        next frame's tokens ``[B, N]`` and the heads on their mean (the cached step and its
        reference share it)."""
        pooled = h.mean(1)
        return self.refined(h, self.logits(h, current), pick), self.reward(h, pooled), self.termination_head(pooled)

    def _prefill(self, tokens, actions, frames, context, cache: KVCache) -> None:
        # the last frame waits in cache.pending for the action that leaves it
        b, f, n = tokens.shape
        if f > 1:  # the last frame's block is cut, so the placeholder action never counts
            x, key_valid = self._window_blocks(tokens, actions, frames, context, actions[:, -1])
            cut = (f - 1) * n
            self._run(x[:, :cut], cache, None if key_valid is None else key_valid[:, :cut])
        cache.pending, cache.pending_index = tokens[:, -1].clone(), frames - 1

    def _extend(self, cache: KVCache, action, frame_index, pick: Pick):
        if cache.pending is None:
            raise RuntimeError("frame decoding extends a cache filled by prefill_window (no pending frame)")
        index = cache.pending_index
        x = self._blocks(cache.pending[:, None], index[:, None], self.embed_actions(action[:, None]),
                         index.new_ones(cache.batch, 1, dtype=torch.bool))
        h = self._run(x, cache)  # (B, N, D): the whole next frame in one pass
        out = self._next_frame(h, cache.pending, pick)
        cache.pending, cache.pending_index = out[0], index + 1
        return out

    def _uncached(self, tokens, actions, frames, context, action, pick: Pick):
        n = tokens.shape[-1]
        x, key_valid = self._window_blocks(tokens, actions, frames, context, action)
        return self._next_frame(self._run(x, key_valid=key_valid)[:, -n:], tokens[:, -1], pick)

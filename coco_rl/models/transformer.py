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

``"token"`` (the original layout, one token per pass as iVideoGPT generates)::

    [SOF_0][z_0,0 .. z_0,N-1] [SOF_1][z_1,0 ..] ... [SOF_f = sof + emb(a_{f-1})][z_f,0 ..] ...

The output at ``SOF_f`` predicts ``z_f,0`` and the output at ``z_f,j`` predicts
``z_f,j+1``; the heads read the output at ``z_f,N-1``. Checkpoints written before
``decoding`` existed are token-decoded and load as such.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F
from tensordict import TensorDict

from .blocks import Block, KVCache, SlotRewardHead
from .tokenizer import FSQ

__all__ = ["TransformerConfig", "WorldTransformer", "KVCache", "READOUTS"]

# the greedy readouts of a token: the most likely code, or the code each FSQ digit's expectation rounds to
READOUTS = ("argmax", "mean")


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
    factored_head: bool = False
    """Predict each FSQ digit of a code (``sum(code_levels)`` logits, summed into the joint
    code's logit) instead of ``vocab_size`` independent codes: codes that share a digit share
    evidence, and the code distribution is the product of the digits'."""
    code_levels: tuple[int, ...] = ()
    """The tokenizer's FSQ levels (synced by ``WorldModelConfig``); needed by ``factored_head``."""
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
    readout that matches ``lambda_pix``'s regression, where the most likely code can stay the
    current one while the mass moves to its neighbours). Sampling ignores it."""
    copy_logit: float = 0.0
    """Frame decoding: the starting value of a learned bonus on the logit of the token the slot
    holds now (0: none). Where most of a frame stays but its tokens flicker, a model must
    otherwise learn to copy before it can learn what the action moves."""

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


class WorldTransformer(nn.Module):
    """The causal decoder: token/action embeddings, blocks, token, reward and termination heads."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        self.config = config
        d = config.n_embd
        self.tok_emb = nn.Embedding(config.vocab_size, d)
        self.frame_emb = nn.Embedding(config.max_frames, d)
        self.slot_emb = nn.Embedding(config.frame_len, d)
        self.sof_context = nn.Parameter(torch.zeros(d))
        self.sof_future = nn.Parameter(torch.zeros(d))
        if config.discrete:
            self.action_emb = nn.Embedding(config.action_dim, d)
        else:
            self.action_emb = nn.Linear(config.action_dim, d, bias=False)
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(d, bias=config.bias)
        if config.factored_head:
            # checked here, not in the config: WorldModelConfig syncs code_levels after building it
            if math.prod(config.code_levels) != config.vocab_size:
                raise ValueError(f"factored_head needs code_levels whose product is vocab_size={config.vocab_size}, "
                                 f"got {config.code_levels}")
            self.lm_head = nn.Linear(d, sum(config.code_levels), bias=False)
            # digit_map[i-th digit's value row, code] = 1: the joint logit is the sum of its digits'
            digits = FSQ(config.code_levels).indices_to_digits(torch.arange(config.vocab_size))  # (V, d)
            rows = [F.one_hot(digits[:, i], lv).T for i, lv in enumerate(config.code_levels)]
            self.register_buffer("digit_map", torch.cat(rows, 0).float(), persistent=False)
        else:
            self.lm_head = nn.Linear(d, config.vocab_size, bias=False)
            self.digit_map = None
        # the mean readout's code of every index; empty (None) until that readout is asked for
        self.register_buffer("code_table", None, persistent=False)
        if config.readout == "mean":
            self._build_code_table()
        # created only when asked for: checkpoints without it keep loading strictly
        self.copy_gain = nn.Parameter(torch.tensor(float(config.copy_logit))) if config.copy_logit > 0 else None
        self.reward_head = nn.Linear(d, 1) if config.reward_head == "linear" else SlotRewardHead(d, config.tokens_per_frame)
        self.termination_head = nn.Linear(d, 1)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * config.n_layer))
        if not config.discrete:
            nn.init.zeros_(self.action_emb.weight)  # the action pathway starts neutral
        # episodes rarely end: an untrained model should not terminate imagined rollouts
        nn.init.constant_(self.termination_head.bias, -4.0)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ------------------------------------------------------------- embeddings
    def embed_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """``[B, K, A]`` one-hot or continuous -> ``[B, K, D]``."""
        if actions.shape[-1] != self.config.action_dim:
            raise ValueError(f"actions must have last dim {self.config.action_dim}, got shape {tuple(actions.shape)}")
        if self.config.discrete:
            a = actions.to(torch.uint8) if actions.dtype == torch.bool else actions
            return self.action_emb(a.argmax(-1))
        return self.action_emb(actions.to(self.tok_emb.weight.dtype))

    def _sof(self, frame_index: int | torch.Tensor, action_emb: torch.Tensor | None, batch: int) -> torch.Tensor:
        """Start-of-frame embedding ``[B, 1, D]`` (with its position; ``frame_index`` an int
        or one index per row ``[B]``)."""
        pos = self.frame_emb.weight[frame_index] + self.slot_emb.weight[0]
        if action_emb is None:
            base = (self.sof_context + pos).expand(batch, -1)
        else:
            base = self.sof_future + pos + action_emb
        return base.unsqueeze(1)

    def _token(self, tokens: torch.Tensor, frame_index: int | torch.Tensor, j: int) -> torch.Tensor:
        """Token ``j`` ``[B]`` of frame ``frame_index`` -> ``[B, 1, D]`` (slot ``j + 1``)."""
        pos = self.frame_emb.weight[frame_index] + self.slot_emb.weight[j + 1]
        return (self.tok_emb(tokens) + pos).unsqueeze(1)

    def embed_sequence(self, context: torch.Tensor, actions: torch.Tensor | None, future: torch.Tensor | None) -> torch.Tensor:
        """Token decoding: the whole teacher-forced sequence ``[B, F * (N + 1), D]`` (``F = C + K``)."""
        b, c, n = context.shape
        k = 0 if future is None else future.shape[1]
        if c + k > self.config.max_frames:
            raise ValueError(f"{c} context + {k} future frames exceed max_frames={self.config.max_frames}")
        frames = context if future is None else torch.cat([context, future], 1)  # (B, F, N)
        f = frames.shape[1]
        pos = self.frame_emb.weight[:f, None] + self.slot_emb.weight[None, 1:]  # (F, N, D)
        tok = self.tok_emb(frames) + pos  # (B, F, N, D)
        sof = (self.sof_context + self.frame_emb.weight[:f] + self.slot_emb.weight[0]).expand(b, f, -1).clone()
        if k:
            sof[:, c:] = self.sof_future + self.frame_emb.weight[c:f] + self.slot_emb.weight[0] + self.embed_actions(actions)
        return torch.cat([sof.unsqueeze(2), tok], 2).flatten(1, 2)

    def embed_window(
        self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """A left-padded window (:class:`~coco_rl.models.window.FrameWindow` prefix):
        ``tokens [B, F, N]``, ``actions [B, F, A]``, row ``b`` valid in its last
        ``frames[b]`` frames, the first ``context[b]`` of them context.

        Returns the sequence ``[B, F * (N + 1), D]`` and its key mask ``[B, F * (N + 1)]``
        (``None`` when no row is padded). Each row's frames get the positions they would
        have alone.
        """
        b, f, n = tokens.shape
        c0 = int(context[0])
        if bool((frames == f).all()) and bool((context == c0).all()):
            return self.embed_sequence(tokens[:, :c0], actions[:, c0:], tokens[:, c0:]), None
        index = torch.arange(f, device=tokens.device)[None, :] - (f - frames)[:, None]  # (B, F) frame positions
        real = index >= 0
        index = index.clamp_min(0)
        is_context = (index < context[:, None])[..., None]
        pos = self.frame_emb(index)  # (B, F, D)
        # same order of additions as embed_sequence: a row alone gets bit-identical embeddings
        tok = self.tok_emb(tokens) + (pos[:, :, None] + self.slot_emb.weight[None, None, 1:])
        sof = torch.where(
            is_context,
            self.sof_context + pos + self.slot_emb.weight[0],
            self.sof_future + pos + self.slot_emb.weight[0] + self.embed_actions(actions),
        )
        x = torch.cat([sof.unsqueeze(2), tok], 2).flatten(1, 2)
        if bool(real.all()):
            return x, None
        return x, real[:, :, None].expand(b, f, n + 1).flatten(1)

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

    # ------------------------------------------------------------------ core
    def _attention_mask(self, t: int, cache: KVCache | None, key_valid: torch.Tensor | None) -> torch.Tensor | str | None:
        """The mask of ``t`` new positions (see :meth:`blocks.Attention.forward`): ``"causal"`` or
        ``None`` while no row is padded and the layout allows it, else a boolean mask,
        ``[B, 1, t, keys]`` for padded rows. A position sees every earlier causal group
        (a token under token decoding, a frame block under frame decoding) and its own."""
        start = 0 if cache is None else cache.length
        end = start + t
        g = self.config.tokens_per_frame if self.config.decoding == "frame" else 1
        valid = key_valid
        if cache is not None and (key_valid is not None or cache.valid is not None):
            if cache.valid is None:
                cache.valid = torch.ones(cache.batch, cache.capacity, dtype=torch.bool, device=self.tok_emb.weight.device)
            cache.valid[:, start:end] = True if key_valid is None else key_valid
            valid = cache.valid[:, :end]
        spans_groups = (end - 1) // g > start // g  # some new query must not see a later new key
        if valid is None:
            if not spans_groups:
                return None
            if cache is None and g == 1:
                return "causal"
        device = self.tok_emb.weight.device
        keys = torch.arange(end, device=device)
        queries = torch.arange(start, end, device=device)[:, None]
        allowed = keys // g <= queries // g  # (t, keys)
        if valid is None:
            return allowed
        # a padding query sees itself, so that no softmax row is empty (NaN); real queries never see padding
        return (allowed & (valid[:, None, :] | (keys == queries)))[:, None]

    def _run(self, x: torch.Tensor, cache: KVCache | None = None, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        mask = self._attention_mask(x.shape[1], cache, key_valid)
        x = self.drop(x)
        for i, block in enumerate(self.blocks):
            x = block(x, cache, i, mask)
        if cache is not None:
            cache.length += x.shape[1]
        return self.ln_f(x)

    def _check(self, context, actions, future):
        if context.ndim != 3 or context.shape[-1] != self.config.tokens_per_frame or context.dtype != torch.long:
            raise ValueError(
                f"context tokens must be int64 [B, C, {self.config.tokens_per_frame}], got {context.dtype} {tuple(context.shape)}"
            )
        if future is not None and (future.shape[0] != context.shape[0] or future.shape[2:] != context.shape[2:]):
            raise ValueError(f"future tokens {tuple(future.shape)} do not match context {tuple(context.shape)}")
        if actions is not None and (actions.ndim != 3 or actions.shape[0] != context.shape[0]):
            raise ValueError(f"actions must be [B, K, A] with B={context.shape[0]}, got {tuple(actions.shape)}")
        if future is not None and actions is not None and actions.shape[1] != future.shape[1]:
            raise ValueError(f"{actions.shape[1]} actions for {future.shape[1]} future frames")

    def forward(self, context: torch.Tensor, actions: torch.Tensor, future: torch.Tensor) -> TensorDict:
        """Teacher-forced prediction of ``future`` ``[B, K, N]`` from ``context`` ``[B, C, N]``
        under ``actions`` ``[B, K, A]``.

        Returns a TensorDict ``[B, K]``: ``logits`` ``[N, V]``, ``hidden`` ``[N, D]`` (the
        states that predict each future token, in grid order), ``reward`` and
        ``termination_logit`` ``[1]``.
        """
        self._check(context, actions, future)
        b, c, n = context.shape
        k = future.shape[1]
        if self.config.decoding == "frame":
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
            hidden, last = h, h.mean(2)  # (B, K, N, D): block f predicts frame f + 1 slot by slot
            current = frames[:, c - 1 :]  # (B, K, N): the tokens each block's slots hold
        else:
            current = None
            h = self._run(self.embed_sequence(context, actions, future))
            h = h.view(b, c + k, n + 1, -1)[:, c:]  # (B, K, N+1, D) future frames
            hidden = h[:, :, :n]  # slot j predicts token j
            last = h[:, :, n]  # saw the whole frame
        return TensorDict(
            logits=self.logits(hidden, current),
            hidden=hidden,
            reward=self.reward(hidden, last),
            termination_logit=self.termination_head(last.detach() if self.config.detach_heads else last),
            batch_size=[b, k],
        )

    def reward(self, slots: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
        """The reward head on a frame's slot states ``[..., N, D]`` (``"slots"``) or their summary
        ``[..., D]`` (``"linear"``) -> ``[..., 1]``; under stop-gradient with ``detach_heads``."""
        x = slots if self.config.reward_head == "slots" else pooled
        return self.reward_head(x.detach() if self.config.detach_heads else x)

    def logits(self, hidden: torch.Tensor, current: torch.Tensor | None = None) -> torch.Tensor:
        """``hidden [..., N, D]`` -> ``[..., N, V]`` (under ``factored_head`` each code's logit is
        the sum of its digits'); with ``copy_logit``, slot ``j``'s logit of
        ``current[..., j]`` (the token it holds now) gains the learned ``copy_gain``."""
        out = self.lm_head(hidden)
        if self.digit_map is not None:
            out = out @ self.digit_map.to(out.dtype)  # (..., sum(levels)) -> (..., V)
        if self.copy_gain is None or current is None:
            return out
        bonus = self.copy_gain.to(out.dtype).expand(current.shape).unsqueeze(-1)
        return out.scatter_add(-1, current.unsqueeze(-1), bonus)

    # ------------------------------------------------------------ generation
    def _build_code_table(self) -> None:
        cfg = self.config
        if math.prod(cfg.code_levels) != cfg.vocab_size:
            raise ValueError(f"readout='mean' needs code_levels whose product is vocab_size={cfg.vocab_size}, "
                             f"got {cfg.code_levels}")
        self._code_fsq = FSQ(cfg.code_levels)
        self.code_table = self._code_fsq.indices_to_codes(torch.arange(cfg.vocab_size, device=self.lm_head.weight.device))

    def set_readout(self, readout: str) -> None:
        """Switch a trained model's greedy readout (``"argmax"`` or ``"mean"``; see
        ``TransformerConfig.readout``). The config follows, so a checkpoint saved afterwards
        keeps the new readout.

        Examples:
            >>> net = WorldTransformer(TransformerConfig.tiny(vocab_size=8, tokens_per_frame=4, action_dim=2,
            ...                                               code_levels=(2, 4)))
            >>> net.set_readout("mean")
            >>> logits = torch.tensor([9.0, 0, 9, 0, 0, 0, 9, 0])  # codes 0, 2, 6: digits (-1, -2), (-1, -1), (-1, 1)
            >>> int(net.mean_code(logits)), int(logits.argmax())  # the mean (-1, -2/3) rounds to code 2
            (2, 0)
        """
        if readout not in READOUTS:
            raise ValueError(f"readout must be 'argmax' or 'mean', got {readout!r}")
        if readout == "mean" and self.code_table is None:
            self._build_code_table()
        self.config.readout = readout

    def mean_code(self, logits: torch.Tensor) -> torch.Tensor:
        """``[..., V]`` -> the code each digit's expectation rounds to, ``[...]`` (``readout="mean"``)."""
        dtype = torch.promote_types(logits.dtype, torch.float32)  # rounding needs more than half precision
        q = logits.to(dtype).softmax(-1) @ self.code_table.to(dtype)  # (..., d), on the FSQ scale
        levels = self._code_fsq.levels
        return self._code_fsq.codes_to_indices(torch.minimum(torch.maximum(q.round(), -(levels // 2)), (levels - 1) // 2))

    def _choose(self, logits: torch.Tensor, temperature: float, top_k: int | None, generator) -> torch.Tensor:
        """``_pick`` with the config's greedy ``readout``."""
        if temperature <= 0 and self.config.readout == "mean":
            return self.mean_code(logits)
        return self._pick(logits, temperature, top_k, generator)

    @staticmethod
    def _pick(logits: torch.Tensor, temperature: float, top_k: int | None, generator) -> torch.Tensor:
        """Greedy (``temperature <= 0``) or a sample of ``softmax(logits / temperature)``,
        restricted to the ``top_k`` largest logits when given: ``[..., V] -> [...]``."""
        if temperature <= 0:
            return logits.argmax(-1)
        if top_k is not None and top_k < logits.shape[-1]:
            # sample among the k survivors only: the same distribution as masking the rest to
            # -inf, without a softmax and a multinomial over the whole vocabulary per position
            values, index = torch.topk(logits, top_k, dim=-1, sorted=False)  # order is irrelevant here
            probs = (values / temperature).softmax(-1)
            choice = torch.multinomial(probs.flatten(0, -2), 1, generator=generator).view(probs.shape[:-1] + (1,))
            return index.gather(-1, choice).squeeze(-1)
        probs = (logits / temperature).softmax(-1)
        return torch.multinomial(probs.flatten(0, -2), 1, generator=generator).view(probs.shape[:-1])

    def _next_frame(self, h: torch.Tensor, current: torch.Tensor, temperature: float, top_k: int | None, generator):
        """Frame decoding: the last block's outputs ``h [B, N, D]`` over the frame ``current
        [B, N]`` -> the next frame's tokens ``[B, N]`` and the heads on their mean (the cached
        step and its reference share it)."""
        pooled = h.mean(1)
        return (self._choose(self.logits(h, current), temperature, top_k, generator), self.reward(h, pooled),
                self.termination_head(pooled))

    def new_cache(self, batch: int, device=None, dtype=None) -> KVCache:
        w = self.tok_emb.weight
        return KVCache(self.config, batch, device or w.device, dtype or w.dtype)

    def prefill_window(
        self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor, cache: KVCache
    ) -> None:
        """Run a left-padded window (see :meth:`embed_window`) into an empty cache. Under
        frame decoding the last frame waits in ``cache.pending`` for the action that leaves it."""
        if cache.length or cache.pending is not None:
            raise RuntimeError("prefill expects an empty cache")
        if self.config.decoding == "token":
            x, key_valid = self.embed_window(tokens, actions, frames, context)
            self._run(x, cache, key_valid)
            return
        b, f, n = tokens.shape
        if f > 1:  # the last frame's block is cut, so the placeholder action never counts
            x, key_valid = self._window_blocks(tokens, actions, frames, context, actions[:, -1])
            cut = (f - 1) * n
            self._run(x[:, :cut], cache, None if key_valid is None else key_valid[:, :cut])
        cache.pending, cache.pending_index = tokens[:, -1].clone(), frames - 1

    def extend_frame(
        self,
        cache: KVCache,
        action: torch.Tensor,
        frame_index: int | torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Generate frame ``frame_index`` (an int, or one position per row ``[B]``) under
        ``action`` ``[B, A]`` on top of the cache.

        Returns ``(tokens [B, N], reward [B, 1], termination_logit [B, 1])``; the cache then
        holds the new frame too.
        """
        b, n = cache.batch, self.config.tokens_per_frame
        if int(torch.as_tensor(frame_index).max()) >= self.config.max_frames:
            raise ValueError(f"frame {frame_index} beyond max_frames={self.config.max_frames}")
        if self.config.decoding == "frame":
            if cache.pending is None:
                raise RuntimeError("frame decoding extends a cache filled by prefill_window (no pending frame)")
            index = cache.pending_index
            x = self._blocks(cache.pending[:, None], index[:, None], self.embed_actions(action[:, None]),
                             index.new_ones(b, 1, dtype=torch.bool))
            h = self._run(x, cache)  # (B, N, D): the whole next frame in one pass
            out = self._next_frame(h, cache.pending, temperature, top_k, generator)
            cache.pending, cache.pending_index = out[0], index + 1
            return out
        x = self._sof(frame_index, self.embed_actions(action[:, None])[:, 0], b)
        out = []
        for j in range(n):
            h = self._run(x, cache)[:, -1]
            tok = self._choose(self.logits(h), temperature, top_k, generator)
            out.append(tok)
            x = self._token(tok, frame_index, j)
        h = self._run(x, cache)[:, -1]  # the last token: reward and termination read it
        return torch.stack(out, 1), self.reward_head(h), self.termination_head(h)

    def frame_uncached(
        self,
        tokens: torch.Tensor,
        actions: torch.Tensor,
        frames: torch.Tensor,
        context: torch.Tensor,
        action: torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The next frame after a left-padded window, recomputing the whole sequence (for every
        token under token decoding): the reference for the KV cache. Same returns as :meth:`extend_frame`."""
        b, f, n = tokens.shape
        if self.config.decoding == "frame":
            x, key_valid = self._window_blocks(tokens, actions, frames, context, action)
            return self._next_frame(self._run(x, key_valid=key_valid)[:, -n:], tokens[:, -1], temperature, top_k,
                                    generator)
        seq_actions = torch.cat([actions, action[:, None]], 1)
        partial = torch.zeros(b, n, dtype=torch.long, device=tokens.device)
        for j in range(n):
            x, key_valid = self.embed_window(torch.cat([tokens, partial[:, None]], 1), seq_actions, frames + 1, context)
            # keep only the positions up to the slot that predicts token j
            length = f * (n + 1) + 1 + j
            h = self._run(x[:, :length], key_valid=None if key_valid is None else key_valid[:, :length])[:, -1]
            partial = partial.clone()
            partial[:, j] = self._choose(self.logits(h), temperature, top_k, generator)
        x, key_valid = self.embed_window(torch.cat([tokens, partial[:, None]], 1), seq_actions, frames + 1, context)
        h = self._run(x, key_valid=key_valid)[:, -1]
        return partial, self.reward_head(h), self.termination_head(h)

    @torch.no_grad()
    def generate(
        self,
        context: torch.Tensor,
        actions: torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
        cache: Literal["full", "frame", "none"] = "full",
    ) -> TensorDict:
        """Open-loop generation of ``K = actions.shape[1]`` frames, any ``K``: past
        ``max_frames`` the window drops its oldest frame before each new one, exactly as
        :class:`~coco_rl.envs.CoCoWorldModelEnv` does (one implementation:
        :class:`~coco_rl.models.window.WindowImaginer`).

        ``cache``: ``"full"`` keeps one KV cache across frames; ``"frame"`` re-encodes the
        whole prefix before each frame and caches only within it (what iVideoGPT does);
        ``"none"`` recomputes the full sequence for every frame, and under token decoding
        for every token (the reference).
        Greedy by default; ``temperature > 0`` samples, optionally from the ``top_k``.
        """
        from .window import FrameWindow, WindowImaginer

        self._check(context, actions, None)
        if cache not in ("full", "frame", "none"):
            raise ValueError(f"cache must be 'full', 'frame' or 'none', got {cache!r}")
        b, k = context.shape[0], actions.shape[1]
        window = FrameWindow.start(context, self.config.max_frames, actions.shape[-1], actions.dtype)
        imaginer = WindowImaginer(self)
        frames, rewards, terms = [], [], []
        for f in range(k):
            tok, r, term, window = imaginer.step(
                window, actions[:, f], cache=cache, temperature=temperature, top_k=top_k, generator=generator
            )
            frames.append(tok)
            rewards.append(r)
            terms.append(term)
        return TensorDict(
            tokens=torch.stack(frames, 1),
            reward=torch.stack(rewards, 1),
            termination_logit=torch.stack(terms, 1),
            batch_size=[b, k],
        )

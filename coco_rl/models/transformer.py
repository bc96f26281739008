"""Action-conditioned causal transformer over frame tokens, with a cross-frame KV cache.

Sequence layout, ``N`` tokens per frame, one slot per frame for its start-of-frame::

    [SOF_0][z_0,0 .. z_0,N-1] [SOF_1][z_1,0 ..] ... [SOF_f = sof + emb(a_{f-1})][z_f,0 ..] ...
     \______ context ______/                         \________ future frame f ________/

Context frames carry a learned "no action" start-of-frame; a future frame ``f`` carries
the embedding of the action that leads to it (discrete: ``nn.Embedding``; continuous: a
zero-initialised linear map, so an untrained action pathway starts neutral). The output
at ``SOF_f`` predicts ``z_f,0`` and the output at ``z_f,j`` predicts ``z_f,j+1``: the
``N`` hidden states ``h_f = out[SOF_f .. z_f,N-2]`` are aligned with frame ``f``'s token
grid (ASC2 flips them along the width). The reward and termination heads read the output
at ``z_f,N-1``, which has seen the whole predicted frame.

Positions are factorised: a frame-index embedding plus an in-frame slot embedding.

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
    >>> gen = net.generate(ctx, act)                  # greedy, cross-frame KV cache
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

__all__ = ["TransformerConfig", "WorldTransformer", "KVCache"]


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

    @property
    def frame_len(self) -> int:
        return self.tokens_per_frame + 1

    @property
    def block_size(self) -> int:
        return self.max_frames * self.frame_len


class KVCache:
    """Preallocated keys/values of every layer for a batch of sequences.

    ``length`` positions are filled. ``valid`` is ``None`` while every position of every row
    is a real one; left-padded windows (rows of different lengths) set it to a
    ``[B, capacity]`` mask of the positions attention may read. The cache lives in the
    model's caller (the env, a generation loop), never in a TensorDict.
    """

    def __init__(self, config: TransformerConfig, batch: int, device, dtype, capacity: int | None = None):
        capacity = capacity or config.block_size
        hd = config.n_embd // config.n_head
        shape = (batch, config.n_head, capacity, hd)
        self.k = [torch.empty(shape, device=device, dtype=dtype) for _ in range(config.n_layer)]
        self.v = [torch.empty(shape, device=device, dtype=dtype) for _ in range(config.n_layer)]
        self.length = 0
        self.capacity = capacity
        self.batch = batch
        self.valid: torch.Tensor | None = None

    def reorder(self, index: torch.Tensor) -> None:
        """Keep the rows ``index`` (e.g. after expanding one prefix to many candidates)."""
        self.k = [k[index] for k in self.k]
        self.v = [v[index] for v in self.v]
        if self.valid is not None:
            self.valid = self.valid[index]
        self.batch = len(index)


class _Attention(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd, bias=cfg.bias)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd, bias=cfg.bias)
        self.dropout = cfg.dropout

    def forward(self, x: torch.Tensor, cache: KVCache | None, layer: int, mask: torch.Tensor | None = None) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(x).split(c, dim=2)
        q, k, v = (z.view(b, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))
        drop = self.dropout if self.training else 0.0
        if cache is None:
            if mask is None:
                y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=True)
            else:
                y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=drop)
        else:
            start = cache.length
            end = start + t
            if end > cache.capacity:
                raise RuntimeError(f"KV cache full: {end} positions > capacity {cache.capacity}")
            cache.k[layer][:, :, start:end] = k
            cache.v[layer][:, :, start:end] = v
            keys, values = cache.k[layer][:, :, :end], cache.v[layer][:, :, :end]
            if mask is not None:
                y = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask, dropout_p=drop)
            elif t == 1:
                y = F.scaled_dot_product_attention(q, keys, values, dropout_p=drop)
            else:
                # new queries see the whole cached prefix and, causally, each other
                mask = torch.ones(t, end, dtype=torch.bool, device=x.device).tril(diagonal=start)
                y = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask, dropout_p=drop)
        return self.proj(y.transpose(1, 2).contiguous().view(b, t, c))


class _Block(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.attn = _Attention(cfg)
        self.ln2 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.n_embd, 4 * cfg.n_embd, bias=cfg.bias),
            nn.GELU(),
            nn.Linear(4 * cfg.n_embd, cfg.n_embd, bias=cfg.bias),
            nn.Dropout(cfg.dropout),
        )

    def forward(self, x, cache, layer, mask=None):
        x = x + self.attn(self.ln1(x), cache, layer, mask)
        return x + self.mlp(self.ln2(x))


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
        self.blocks = nn.ModuleList(_Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(d, bias=config.bias)
        self.lm_head = nn.Linear(d, config.vocab_size, bias=False)
        self.reward_head = nn.Linear(d, 1)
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
        """Whole teacher-forced sequence ``[B, F * (N + 1), D]`` (``F = C + K``)."""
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

    # ------------------------------------------------------------------ core
    def _attention_mask(self, t: int, cache: KVCache | None, key_valid: torch.Tensor | None) -> torch.Tensor | None:
        """``[B, 1, t, keys]`` for padded rows, ``None`` when no row is padded (plain causal)."""
        if cache is None:
            if key_valid is None:
                return None
            start, valid = 0, key_valid
        else:
            if key_valid is None and cache.valid is None:
                return None
            start = cache.length
            if cache.valid is None:
                cache.valid = torch.ones(cache.batch, cache.capacity, dtype=torch.bool, device=self.tok_emb.weight.device)
            cache.valid[:, start : start + t] = True if key_valid is None else key_valid
            valid = cache.valid[:, : start + t]
        end = start + t
        keys = torch.arange(end, device=valid.device)
        queries = torch.arange(start, end, device=valid.device)[:, None]
        # a padding query sees itself, so that no softmax row is empty (NaN); real queries never see padding
        allowed = (keys <= queries) & (valid[:, None, :] | (keys == queries))
        return allowed[:, None]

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
        h = self._run(self.embed_sequence(context, actions, future))
        h = h.view(b, c + k, n + 1, -1)[:, c:]  # (B, K, N+1, D) future frames
        hidden = h[:, :, :n]  # slot j predicts token j
        last = h[:, :, n]  # saw the whole frame
        return TensorDict(
            logits=self.lm_head(hidden),
            hidden=hidden,
            reward=self.reward_head(last),
            termination_logit=self.termination_head(last),
            batch_size=[b, k],
        )

    # ------------------------------------------------------------ generation
    @staticmethod
    def _pick(logits: torch.Tensor, temperature: float, top_k: int | None, generator) -> torch.Tensor:
        if temperature <= 0:
            return logits.argmax(-1)
        logits = logits / temperature
        if top_k is not None:
            kth = torch.topk(logits, min(top_k, logits.shape[-1]), dim=-1).values[..., -1:]
            logits = logits.masked_fill(logits < kth, float("-inf"))
        probs = logits.softmax(-1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    def new_cache(self, batch: int, device=None, dtype=None) -> KVCache:
        w = self.tok_emb.weight
        return KVCache(self.config, batch, device or w.device, dtype or w.dtype)

    def prefill(
        self, context: torch.Tensor, cache: KVCache, actions: torch.Tensor | None = None, future: torch.Tensor | None = None
    ) -> None:
        """Run a prefix into an empty cache: context frames ``[B, C, N]`` and, optionally,
        frames already imagined after them (``future [B, F, N]`` under ``actions [B, F, A]``)."""
        if cache.length:
            raise RuntimeError("prefill expects an empty cache")
        if future is not None and future.shape[1] == 0:
            future = actions = None
        self._run(self.embed_sequence(context, actions, future), cache)

    def prefill_window(
        self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor, cache: KVCache
    ) -> None:
        """Run a left-padded window (see :meth:`embed_window`) into an empty cache."""
        if cache.length:
            raise RuntimeError("prefill expects an empty cache")
        x, key_valid = self.embed_window(tokens, actions, frames, context)
        self._run(x, cache, key_valid)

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
        x = self._sof(frame_index, self.embed_actions(action[:, None])[:, 0], b)
        out = []
        for j in range(n):
            h = self._run(x, cache)[:, -1]
            tok = self._pick(self.lm_head(h), temperature, top_k, generator)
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
        """The next frame after a left-padded window, recomputing the whole sequence for every
        token (the reference for the KV cache). Same returns as :meth:`extend_frame`."""
        b, f, n = tokens.shape
        seq_actions = torch.cat([actions, action[:, None]], 1)
        partial = torch.zeros(b, n, dtype=torch.long, device=tokens.device)
        for j in range(n):
            x, key_valid = self.embed_window(torch.cat([tokens, partial[:, None]], 1), seq_actions, frames + 1, context)
            # keep only the positions up to the slot that predicts token j
            length = f * (n + 1) + 1 + j
            h = self._run(x[:, :length], key_valid=None if key_valid is None else key_valid[:, :length])[:, -1]
            partial = partial.clone()
            partial[:, j] = self._pick(self.lm_head(h), temperature, top_k, generator)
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
        ``"none"`` recomputes the full sequence for every token (the reference).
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

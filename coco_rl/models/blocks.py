"""The transformer's layers: the KV cache it fills across frames, causal self-attention that
writes into that cache, the pre-norm block (with the optional depthwise convolution over the
token grid), and the slot reward head. ``TransformerTrunk`` (``trunk.py``) assembles them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

if TYPE_CHECKING:  # the config lives with the model that it configures
    from .transformer import TransformerConfig

__all__ = ["KVCache", "Attention", "Block", "SlotRewardHead"]


class SlotRewardHead(nn.Module):
    """A reward from every slot of a frame: ``[..., N, D] -> [..., 1]`` (each slot projected to
    ``proj`` dims, the frame's ``N * proj`` values through a one-hidden-layer MLP)."""

    def __init__(self, d: int, n: int, proj: int = 8, width: int = 256):
        super().__init__()
        self.proj = nn.Linear(d, proj)
        self.mlp = nn.Sequential(nn.Linear(n * proj, width), nn.GELU(), nn.Linear(width, 1))

    def forward(self, slots: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.proj(slots).flatten(-2))


class KVCache:
    """Preallocated keys/values of every layer for a batch of sequences.

    ``length`` positions are filled. ``valid`` is ``None`` while every position of every row
    is a real one; left-padded windows (rows of different lengths) set it to a
    ``[B, capacity]`` mask of the positions attention may read. Under frame decoding the
    newest frame is not in the cache yet (its block needs the next action): ``pending``
    holds its tokens ``[B, N]`` and ``pending_index`` its frame position ``[B]``. The cache
    lives in the model's caller (the env, a generation loop), never in a TensorDict.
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
        self.pending: torch.Tensor | None = None
        self.pending_index: torch.Tensor | None = None

    def _rows(self, buf: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        # only the filled positions are copied: the capacity past `length` holds nothing yet
        out = buf.new_empty((len(index), *buf.shape[1:]))
        out[:, :, : self.length] = buf[index, :, : self.length]
        return out

    def reorder(self, index: torch.Tensor) -> None:
        """Keep the rows ``index`` (e.g. after expanding one prefix to many candidates)."""
        self.k = [self._rows(k, index) for k in self.k]
        self.v = [self._rows(v, index) for v in self.v]
        if self.valid is not None:
            self.valid = self.valid[index]
        if self.pending is not None:
            self.pending, self.pending_index = self.pending[index], self.pending_index[index]
        self.batch = len(index)


class Attention(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd, bias=cfg.bias)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd, bias=cfg.bias)
        self.dropout = cfg.dropout

    def forward(self, x: torch.Tensor, cache: KVCache | None, layer: int, mask: torch.Tensor | str | None = None) -> torch.Tensor:
        """``mask``: ``"causal"`` (no cache), a boolean ``[(B, 1,) t, keys]`` mask, or ``None``
        (every query sees every key: a new block on top of a cache)."""
        b, t, c = x.shape
        q, k, v = self.qkv(x).split(c, dim=2)
        q, k, v = (z.view(b, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))
        drop = self.dropout if self.training else 0.0
        if cache is not None:
            start = cache.length
            end = start + t
            if end > cache.capacity:
                raise RuntimeError(f"KV cache full: {end} positions > capacity {cache.capacity}")
            cache.k[layer][:, :, start:end] = k
            cache.v[layer][:, :, start:end] = v
            k, v = cache.k[layer][:, :, :end], cache.v[layer][:, :, :end]
        if isinstance(mask, str):
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=True)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=drop)
        return self.proj(y.transpose(1, 2).contiguous().view(b, t, c))


class Block(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.attn = Attention(cfg)
        self.ln2 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.n_embd, 4 * cfg.n_embd, bias=cfg.bias),
            nn.GELU(),
            nn.Linear(4 * cfg.n_embd, cfg.n_embd, bias=cfg.bias),
            nn.Dropout(cfg.dropout),
        )
        # neighbouring cells of a frame see each other directly (a move shifts the agent one
        # cell): attention would first have to learn 2-D offsets from absolute positions
        self.grid = math.isqrt(cfg.tokens_per_frame)
        self.grid_conv = nn.Conv2d(4 * cfg.n_embd, 4 * cfg.n_embd, 3, padding=1, groups=4 * cfg.n_embd) if cfg.uses_grid_conv else None

    def forward(self, x, cache, layer, mask=None):
        x = x + self.attn(self.ln1(x), cache, layer, mask)
        if self.grid_conv is None:
            return x + self.mlp(self.ln2(x))
        h = self.mlp[0](self.ln2(x))  # (B, F * N, 4D): whole frame blocks
        b, length, c = h.shape
        g = self.grid
        grid = h.view(b * length // (g * g), g, g, c).permute(0, 3, 1, 2)  # (B * F, 4D, g, g)
        h = h + self.grid_conv(grid).permute(0, 2, 3, 1).reshape(b, length, c)
        return x + self.mlp[3](self.mlp[2](self.mlp[1](h)))

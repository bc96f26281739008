"""Video tokenizer: a per-frame autoencoder with finite scalar quantisation (FSQ).

A frame ``[3, 64, 64]`` becomes an ``h x w`` grid of discrete codes (8x8 by default) and
back. The encoder embeds non-overlapping ``p x p`` patches (``p = 64 / 8``), mixes them
with residual 3x3 convolutions on the grid and projects each cell to ``d`` FSQ
channels; the decoder mirrors this and refines at full resolution.

FSQ (Mentzer et al., 2023) rounds each of the ``d`` bounded channels to one of
``levels[i]`` values; the code index is the mixed-radix number of the rounded values, so
the implicit codebook has ``prod(levels)`` entries and nothing to learn or collapse.
Codebook usage is still reported (:meth:`VideoTokenizer.codebook_usage`).

FSQ stays ours rather than ``vector-quantize-pytorch``'s (1.32.0, measured beside CPU torch
2.13.0): its bound scales ``tanh`` by ``(L - 1)(1 + 1e-3) / 2`` where ours uses
``(1 - 1e-3)``, so for encoder outputs ``z ~ N(0, 2^2)`` 0.71% of the cells get another code
at levels ``(8, 5, 5, 5)`` and 1.36% at ``(8, 8, 8, 5, 5, 5)`` (tokenizers trained here would
decode differently); it refuses a level of 2 unless its other quantiser is chosen (we allow
levels >= 2), returns int32 ids, and brings einx, loguru, frozendict and torch-einops-utils
for these forty lines. Index order (mixed radix, first level fastest) and the
straight-through gradient are the same; their speeds did not differ beyond the noise of a
shared machine.

Examples:
    >>> import torch
    >>> from coco_rl.models.tokenizer import TokenizerConfig, VideoTokenizer
    >>> tok = VideoTokenizer(TokenizerConfig.tiny())
    >>> frames = torch.randint(0, 256, (2, 5, 3, 64, 64), dtype=torch.uint8)  # any leading dims
    >>> tokens = tok.encode(frames)
    >>> tokens.shape, tokens.dtype, tok.vocab_size
    (torch.Size([2, 5, 64]), torch.int64, 1000)
    >>> tok.decode(tokens).shape
    torch.Size([2, 5, 3, 64, 64])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from ..frames import to_float

__all__ = ["TokenizerConfig", "FSQ", "VideoTokenizer"]


ENCODER_NORMS = ("group", "channel")
"""The encoder normalisations ``TokenizerConfig.encoder_norm`` takes."""
ENCODER_KERNELS = (1, 3)
"""The residual-convolution kernels ``TokenizerConfig.encoder_kernel`` takes."""


@dataclass
class TokenizerConfig:
    """Tokenizer architecture."""

    image_size: int = 64
    """Frame side in pixels (square frames)."""
    grid: int = 8
    """Token grid side ``h = w``; ``image_size`` must be a multiple of it."""
    channels: int = 128
    """Width of the grid-level convolutions."""
    res_blocks: int = 2
    """Residual 3x3 blocks on each side of the quantiser."""
    pixel_channels: int = 32
    """Width of the full-resolution refinement of the decoder."""
    levels: tuple[int, ...] = (8, 5, 5, 5)
    """FSQ levels per code channel; the vocabulary is their product."""
    encoder_norm: str = "group"
    """Encoder normalisation: ``"group"`` (GroupNorm: statistics over the whole frame, so a move
    anywhere shifts every token's latent) or ``"channel"`` (LayerNorm over channels at each
    position: a token depends only on the pixels near its patch)."""
    encoder_kernel: int = 3
    """Kernel of the encoder's residual convolutions: 3 lets a token see 2 patches around per
    block; 1 makes the encoder a per-patch MLP (with ``encoder_norm="channel"``, a token
    changes only where its own patch does)."""

    @classmethod
    def tiny(cls) -> "TokenizerConfig":
        """Trains on CPU in minutes (Mini-SSMB, tests)."""
        return cls(channels=64, res_blocks=1, pixel_channels=16)

    @classmethod
    def base(cls) -> "TokenizerConfig":
        """Real camera frames (BAIR, RoboNet, MetaWorld) on a GPU."""
        return cls(channels=256, res_blocks=4, pixel_channels=64, levels=(8, 8, 8, 5, 5, 5))

    def __post_init__(self):
        if self.image_size % self.grid:
            raise ValueError(f"image_size {self.image_size} is not a multiple of grid {self.grid}")
        self.levels = tuple(int(x) for x in self.levels)
        if any(level < 2 for level in self.levels):
            raise ValueError(f"FSQ levels must be >= 2, got {self.levels}")
        if self.encoder_kernel not in ENCODER_KERNELS:
            raise ValueError(f"encoder_kernel must be 1 or 3, got {self.encoder_kernel}")
        if self.encoder_norm not in ENCODER_NORMS:
            raise ValueError(f"encoder_norm must be 'group' or 'channel', got {self.encoder_norm!r}")

    @property
    def tokens_per_frame(self) -> int:
        return self.grid * self.grid

    @property
    def vocab_size(self) -> int:
        out = 1
        for level in self.levels:
            out *= level
        return out


class FSQ(nn.Module):
    """Finite scalar quantisation with a straight-through gradient."""

    def __init__(self, levels: tuple[int, ...]):
        super().__init__()
        levels_t = torch.tensor(levels, dtype=torch.long)
        self.register_buffer("levels", levels_t, persistent=False)
        basis = torch.cumprod(torch.tensor([1, *levels[:-1]], dtype=torch.long), 0)
        self.register_buffer("basis", basis, persistent=False)
        self.dim = len(levels)

    def _bound(self, z: torch.Tensor) -> torch.Tensor:
        levels = self.levels.to(z.dtype)
        half = (levels - 1) * (1 - 1e-3) / 2
        # even level counts get a half-step offset so that rounding yields exactly L values
        offset = torch.where(self.levels % 2 == 0, 0.5, 0.0).to(z.dtype)
        shift = torch.atanh(offset / half)
        return torch.tanh(z + shift) * half - offset

    def quantize(self, z: torch.Tensor) -> torch.Tensor:
        """``(..., d)`` -> integer-valued codes in ``[-L//2, ...]`` (straight-through)."""
        bounded = self._bound(z)
        return bounded + (bounded.round() - bounded).detach()

    def codes_to_indices(self, q: torch.Tensor) -> torch.Tensor:
        digits = (q.round().long() + self.levels // 2)  # (..., d) in [0, L)
        return (digits * self.basis).sum(-1)

    def indices_to_digits(self, indices: torch.Tensor) -> torch.Tensor:
        """Code indices ``(...)`` -> their mixed-radix digits ``(..., d)``, digit ``i`` in ``[0, levels[i])``."""
        return (indices.unsqueeze(-1) // self.basis) % self.levels

    def indices_to_codes(self, indices: torch.Tensor) -> torch.Tensor:
        return (self.indices_to_digits(indices) - self.levels // 2).float()

    def normalize(self, q: torch.Tensor) -> torch.Tensor:
        """Integer codes -> roughly [-1, 1], the scale the decoder sees."""
        return q / (self.levels // 2).to(q.dtype)


class ChannelNorm(nn.Module):
    """LayerNorm over the channels of ``[B, C, H, W]`` at each position (no spatial statistics)."""

    def __init__(self, c: int):
        super().__init__()
        self.norm = nn.LayerNorm(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def _norm(kind: str, c: int) -> nn.Module:
    return ChannelNorm(c) if kind == "channel" else nn.GroupNorm(8, c)


class _ResBlock(nn.Module):
    def __init__(self, c: int, norm: str = "group", kernel: int = 3):
        super().__init__()
        self.block = nn.Sequential(
            _norm(norm, c), nn.SiLU(), nn.Conv2d(c, c, kernel, padding=kernel // 2),
            _norm(norm, c), nn.SiLU(), nn.Conv2d(c, c, kernel, padding=kernel // 2),
        )

    def forward(self, x):
        return x + self.block(x)


class VideoTokenizer(nn.Module):
    """Frames ``[..., 3, H, W]`` <-> tokens ``[..., h*w]`` (raster order)."""

    def __init__(self, config: TokenizerConfig):
        super().__init__()
        self.config = config
        c, p = config.channels, config.image_size // config.grid
        self.patch = p
        self.fsq = FSQ(config.levels)
        self.encoder = nn.Sequential(
            nn.Conv2d(3, c, kernel_size=p, stride=p),
            *[_ResBlock(c, config.encoder_norm, config.encoder_kernel) for _ in range(config.res_blocks)],
            _norm(config.encoder_norm, c), nn.SiLU(), nn.Conv2d(c, self.fsq.dim, 1),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(self.fsq.dim, c, 1),
            *[_ResBlock(c) for _ in range(config.res_blocks)],
            nn.GroupNorm(8, c), nn.SiLU(),
            nn.ConvTranspose2d(c, config.pixel_channels, kernel_size=p, stride=p),
        )
        self.refine = nn.Sequential(
            nn.SiLU(), nn.Conv2d(config.pixel_channels, config.pixel_channels, 3, padding=1),
            nn.SiLU(), nn.Conv2d(config.pixel_channels, 3, 3, padding=1),
        )

    @property
    def vocab_size(self) -> int:
        return self.config.vocab_size

    @property
    def _dtype(self) -> torch.dtype:
        return self.encoder[0].weight.dtype

    @property
    def tokens_per_frame(self) -> int:
        return self.config.tokens_per_frame

    def _check(self, pixels: torch.Tensor) -> None:
        s = self.config.image_size
        if pixels.ndim < 4 or tuple(pixels.shape[-3:]) != (3, s, s):
            raise ValueError(f"frames must be [..., 3, {s}, {s}], got shape {tuple(pixels.shape)}")

    def quantized_latents(self, pixels: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` -> integer codes ``[B, h, w, d]`` (straight-through)."""
        z = self.encoder(pixels * 2 - 1)  # (B, d, h, w)
        return self.fsq.quantize(rearrange(z, "b d h w -> b h w d"))

    def _decode_codes(self, q: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        x = rearrange(self.fsq.normalize(q), "b h w d -> b d h w")
        x = self._run_part(self.decoder, x, frozen)
        return self._run_part(self.refine, x, frozen) + 0.5  # (B, 3, H, W), centred on mid-grey

    @staticmethod
    def _run_part(part: nn.Module, x: torch.Tensor, frozen: bool) -> torch.Tensor:
        if not frozen:
            return part(x)
        # the weights enter as constants, so the tokenizer's .grad stays untouched (its own
        # optimiser, e.g. MBPO's, must not step on another loss's gradients)
        weights = {n: p.detach() for n, p in part.named_parameters()}
        return torch.func.functional_call(part, (weights, dict(part.named_buffers())), (x,))

    def decode_latents(self, q: torch.Tensor, *, frozen: bool = True) -> torch.Tensor:
        """Codes on the FSQ scale ``[..., h*w, d]`` (each digit in ``[-(L//2), (L-1)//2]``, any
        real value, e.g. a code's expectation under the transformer's softmax) -> frames
        ``[..., 3, H, W]``, differentiable in ``q``. ``frozen``: no gradient reaches the
        tokenizer's own weights (a loss through the decoder trains only what produced ``q``).

        Examples:
            >>> import torch
            >>> from coco_rl.models.tokenizer import TokenizerConfig, VideoTokenizer
            >>> tok = VideoTokenizer(TokenizerConfig.tiny())
            >>> tokens = torch.randint(0, tok.vocab_size, (2, 64))
            >>> q = tok.fsq.indices_to_codes(tokens)                       # (2, 64, 4)
            >>> torch.allclose(tok.decode_latents(q).clamp(0, 1), tok.decode(tokens))
            True
        """
        g, d = self.config.grid, self.fsq.dim
        if q.ndim < 2 or tuple(q.shape[-2:]) != (g * g, d):
            raise ValueError(f"latents must be [..., {g * g}, {d}], got shape {tuple(q.shape)}")
        lead = q.shape[:-2]
        out = self._decode_codes(q.reshape(-1, g, g, d).to(self._dtype), frozen)
        return out.reshape(*lead, *out.shape[-3:])

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training pass on ``[B, 3, H, W]``: ``(reconstruction, tokens [B, h*w])``."""
        self._check(pixels)
        q = self.quantized_latents(to_float(pixels, self._dtype))
        return self._decode_codes(q), self.fsq.codes_to_indices(q).flatten(1)

    @torch.no_grad()
    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """Frames ``[..., 3, H, W]`` (uint8 or float in [0, 1]) -> tokens ``[..., h*w]`` int64."""
        self._check(pixels)
        lead = pixels.shape[:-3]
        flat = to_float(pixels.reshape(-1, *pixels.shape[-3:]), self._dtype)
        q = self.quantized_latents(flat)
        return self.fsq.codes_to_indices(q).reshape(*lead, -1)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Tokens ``[..., h*w]`` -> frames ``[..., 3, H, W]`` float in [0, 1]."""
        g, n = self.config.grid, self.config.tokens_per_frame
        if tokens.shape[-1] != n or tokens.dtype != torch.long:
            raise ValueError(f"tokens must be int64 [..., {n}], got {tokens.dtype} {tuple(tokens.shape)}")
        if tokens.numel() and (tokens.min() < 0 or tokens.max() >= self.vocab_size):
            raise ValueError(f"token ids outside [0, {self.vocab_size}): min {int(tokens.min())}, max {int(tokens.max())}")
        lead = tokens.shape[:-1]
        q = self.fsq.indices_to_codes(tokens.reshape(-1, g, g)).to(self._dtype)
        out = self._decode_codes(q).clamp(0, 1)
        return out.reshape(*lead, *out.shape[-3:])


    def codebook_usage(self, tokens: torch.Tensor) -> dict:
        """Share of the codebook used and the code perplexity over a batch of tokens."""
        counts = torch.bincount(tokens.reshape(-1), minlength=self.vocab_size).double()
        p = counts / counts.sum()
        nz = p[p > 0]
        return {
            "codes_used": int((counts > 0).sum()),
            "usage": float((counts > 0).double().mean()),
            "perplexity": float(torch.exp(-(nz * nz.log()).sum())),
        }

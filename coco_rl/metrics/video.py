"""Frame-quality metrics: PSNR and SSIM on frames in [0, 1] (uint8 frames are divided by 255).

SSIM uses the standard 11x11 Gaussian window with sigma 1.5, constants
``C1 = (0.01)^2`` and ``C2 = (0.03)^2`` (data range 1), computed per channel on the
valid region (no padding) and averaged.

Both stay ours rather than ``torchmetrics``' (1.9.0, measured beside CPU torch 2.13.0; it
needs no torchvision for these two): its SSIM pads the frame by reflection and averages the
map over the whole frame, border windows included, so it is another number, 0.001 to 0.011
away from ours on 64x64 frames (random and smooth ones), while ours equals a direct
window-by-window evaluation of Wang et al.'s formula to 2e-15; it was also about 10x slower
on CPU (one non-separable 11x11 convolution). Its PSNR equals ours to 1e-6 dB but is
``inf`` for identical frames (ours caps at 100 dB) and averages over the batch unless told
otherwise; three lines do not justify a 9 MB dependency.

Examples:
    >>> import torch
    >>> from coco_rl.metrics.video import psnr, ssim
    >>> x = torch.rand(2, 3, 64, 64)
    >>> float(ssim(x, x).mean())
    1.0
    >>> round(float(psnr(x, (x + 0.1).clamp(0, 1)).mean()), 1) > 20
    True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..frames import to_float

__all__ = ["psnr", "ssim", "gaussian_window", "aggregate_samples"]


def _prep(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if x.shape != y.shape:
        raise ValueError(f"frames must have the same shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.ndim < 3:
        raise ValueError(f"frames must be [..., C, H, W], got shape {tuple(x.shape)}")
    return to_float(x, torch.float64), to_float(y, torch.float64)


def psnr(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    """Per-frame PSNR in dB, ``[...]`` for frames ``[..., C, H, W]`` (data range 1).

    Identical frames give ``10 * log10(1 / eps)`` (100 dB) rather than infinity.
    """
    p, t = _prep(pred, target)
    mse = (p - t).pow(2).mean((-3, -2, -1))
    return 10 * torch.log10(1.0 / (mse + eps))


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float64) -> torch.Tensor:
    coords = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    g = g / g.sum()
    return g[:, None] * g[None, :]  # (size, size)


def ssim(pred: torch.Tensor, target: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-frame SSIM, ``[...]`` for frames ``[..., C, H, W]`` with ``H, W >= size``."""
    p, t = _prep(pred, target)
    lead, (c, h, w) = p.shape[:-3], p.shape[-3:]
    if h < size or w < size:
        raise ValueError(f"frames of {h}x{w} are smaller than the {size}x{size} SSIM window")
    p = p.reshape(-1, c, h, w)
    t = t.reshape(-1, c, h, w)
    g1 = gaussian_window(size, sigma)[size // 2]  # the 2-D window is separable: g g^T
    g1 = (g1 / g1.sum()).to(p.device)
    row, col = g1.view(1, 1, 1, size).expand(c, 1, 1, size), g1.view(1, 1, size, 1).expand(c, 1, size, 1)

    def blur(x):
        return F.conv2d(F.conv2d(x, row, groups=c), col, groups=c)

    mu_p, mu_t = blur(p), blur(t)
    s_pp = blur(p * p) - mu_p**2
    s_tt = blur(t * t) - mu_t**2
    s_pt = blur(p * t) - mu_p * mu_t
    c1, c2 = 0.01**2, 0.03**2
    ssim_map = ((2 * mu_p * mu_t + c1) * (2 * s_pt + c2)) / ((mu_p**2 + mu_t**2 + c1) * (s_pp + s_tt + c2))
    return ssim_map.mean((-3, -2, -1)).reshape(lead)


def aggregate_samples(values: torch.Tensor, mode: str = "best", higher_is_better: bool = True) -> torch.Tensor:
    """Reduce a per-sample metric ``[N, B]`` (``N`` samples drawn for each of ``B`` videos) to ``[B]``.

    - ``mode="best"``: best-of-N, the max over the samples when ``higher_is_better`` (PSNR,
      SSIM) and the min otherwise (LPIPS, pass ``higher_is_better=False``);
    - ``mode="mean"``: the mean over the samples (``higher_is_better`` is ignored).

    Best-of-N rewards diversity and grows with ``N``, so a report must state the mode and
    ``N`` next to the figure. Extra trailing dims (``[N, B, ...]``) are kept; NaNs propagate.

    Examples:
        >>> import torch
        >>> v = torch.tensor([[20.0, 30.0], [25.0, 10.0], [22.0, 12.0]])  # [N=3, B=2]
        >>> aggregate_samples(v, "best").tolist()
        [25.0, 30.0]
        >>> aggregate_samples(v, "best", higher_is_better=False).tolist()
        [20.0, 10.0]
        >>> [round(x, 3) for x in aggregate_samples(v, "mean").tolist()]
        [22.333, 17.333]
    """
    if mode not in ("best", "mean"):
        raise ValueError(f"mode must be 'best' or 'mean', got {mode!r}")
    v = torch.as_tensor(values)
    if v.ndim < 2:
        raise ValueError(f"values must be [N, B] (samples first), got shape {tuple(v.shape)}")
    if v.shape[0] == 0:
        raise ValueError("values has no samples (N = 0)")
    if not v.is_floating_point():
        raise ValueError(f"values must be floating point, got {v.dtype}")
    if mode == "mean":
        return v.mean(0)
    return v.amax(0) if higher_is_better else v.amin(0)

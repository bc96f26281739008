"""The one uint8 <-> float frame conversion.

Frames are stored and exchanged as uint8 in [0, 255]; networks and metrics work on float
in [0, 1]. :func:`to_float` divides uint8 by 255 (float frames pass through, checked when
asked); :func:`to_uint8` clamps to [0, 1], multiplies by 255 and rounds to the nearest
level, halves to even (``torch.round``): ``0.5/255 -> 0``, ``1.5/255 -> 2``. The product is
taken in at least float32, so a bfloat16 frame is not rounded twice. uint8 -> float32 (or
float64) -> uint8 gives back every value.

Examples:
    >>> import torch
    >>> from coco_rl.frames import to_float, to_uint8
    >>> to_float(torch.tensor([0, 51, 255], dtype=torch.uint8)).tolist()
    [0.0, 0.20000000298023224, 1.0]
    >>> to_uint8(torch.tensor([-0.1, 0.5 / 255, 1.5 / 255, 0.5, 1.2])).tolist()
    [0, 0, 2, 128, 255]
"""

from __future__ import annotations

import torch

__all__ = ["to_float", "to_uint8"]


def to_float(
    frames: torch.Tensor, dtype: torch.dtype = torch.float32, check_range: bool = False, name: str = "frames"
) -> torch.Tensor:
    """uint8 frames -> ``dtype`` in [0, 1]; floating frames are cast to ``dtype``.

    ``check_range`` also rejects floating frames outside [0, 1] (1e-4 slack), which catches
    frames in [-1, 1] or [0, 255] handed to a metric; other dtypes always raise.
    """
    if frames.dtype == torch.uint8:
        return frames.to(dtype) / 255.0
    if not frames.is_floating_point():
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got dtype {frames.dtype}")
    if check_range and frames.numel():
        lo, hi = float(frames.detach().min()), float(frames.detach().max())
        if lo < -1e-4 or hi > 1 + 1e-4:
            raise ValueError(f"float {name} must be in [0, 1] (not [-1, 1] or [0, 255]), got values in [{lo:.3g}, {hi:.3g}]")
    return frames.to(dtype)


def to_uint8(frames: torch.Tensor) -> torch.Tensor:
    """Float frames in [0, 1] -> uint8 (clamped, nearest level, halves to even); uint8 passes through."""
    if frames.dtype == torch.uint8:
        return frames
    if not frames.is_floating_point():
        raise ValueError(f"frames must be uint8 or float in [0, 1], got dtype {frames.dtype}")
    if frames.dtype != torch.float64:
        frames = frames.float()
    return (frames.detach().clamp(0, 1) * 255).round().to(torch.uint8)

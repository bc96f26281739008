"""What both evaluations share: which states / clips to look at, and the training curves."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..viz import _pyplot, save_figure

__all__ = ["spread_indices", "save_curves"]


def spread_indices(n: int, k: int) -> torch.Tensor:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``k <= 0`` or ``k >= n``):
    the states, clips or grid rows an evaluation looks at.

    Examples:
        >>> spread_indices(10, 3).tolist(), spread_indices(4, 0).tolist()
        ([0, 4, 9], [0, 1, 2, 3])
    """
    k = n if k <= 0 else min(k, n)
    return torch.linspace(0, n - 1, k).round().long().unique()


def save_curves(history: list[dict], path: str | os.PathLike, title: str = "") -> Path:
    """ARC_ref / ARC_inv / DE over training steps (the paper's Fig. 3) as a PNG.

    Examples:
        >>> import tempfile
        >>> hist = [{"step": s, "ARC_ref": 0.3, "ARC_inv": 0.3, "DE": 1.0} for s in (0, 10)]
        >>> save_curves(hist, tempfile.mkdtemp() + "/c.png").suffix
        '.png'
    """
    plt = _pyplot()
    steps = [h["step"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for ax, key, chance in zip(axes, ("ARC_ref", "ARC_inv", "DE"), (1 / 3, 1 / 3, None)):
        ax.plot(steps, [h[key] for h in history], marker="o")
        if chance is not None:
            ax.axhline(chance, color="grey", linestyle="--", linewidth=0.8, label="chance")
            ax.legend(fontsize=7)
        ax.set_title(key)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)

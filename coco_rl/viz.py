"""Frame grids and curves as PNG files (matplotlib, headless).

Examples:
    >>> import tempfile, torch
    >>> from coco_rl.viz import save_frame_grid
    >>> frames = torch.randint(0, 256, (2, 3, 3, 16, 16), dtype=torch.uint8)  # (rows, cols, C, H, W)
    >>> path = save_frame_grid(frames, tempfile.mkdtemp() + "/grid.png", col_labels=["a", "b", "c"])
    >>> path.name
    'grid.png'
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import torch

from .frames import to_uint8
from .io import atomic_file

__all__ = ["save_frame_grid", "save_figure"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display on servers and CI
    import matplotlib.pyplot as plt

    return plt


def save_frame_grid(
    frames: torch.Tensor,
    path: str | os.PathLike,
    row_labels: Sequence[str] | None = None,
    col_labels: Sequence[str] | None = None,
    title: str | None = None,
    scale: float = 1.2,
) -> Path:
    """Write ``frames`` ``[rows, cols, 3, H, W]`` (uint8, or float in [0, 1]) as a labelled PNG grid."""
    if frames.ndim != 5 or frames.shape[2] != 3:
        raise ValueError(f"frames must be [rows, cols, 3, H, W], got {tuple(frames.shape)}")
    rows, cols = frames.shape[:2]
    images = to_uint8(frames).permute(0, 1, 3, 4, 2).cpu().numpy()
    plt = _pyplot()
    fig, axes = plt.subplots(rows, cols, figsize=(cols * scale, rows * scale), squeeze=False)
    for r in range(rows):
        for c in range(cols):
            ax = axes[r][c]
            ax.imshow(images[r, c], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0 and col_labels is not None:
                ax.set_title(col_labels[c], fontsize=8)
            if c == 0 and row_labels is not None:
                ax.set_ylabel(row_labels[r], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write a matplotlib figure as PNG atomically (temporary file, then rename) and close it."""
    # tight_layout ignores a suptitle: keep a strip of ~0.35 inch for it above the axes
    top = 1.0 - 0.35 / fig.get_figheight() if fig._suptitle is not None else 1.0
    fig.tight_layout(rect=(0, 0, 1, top))
    path = Path(path)
    try:
        with atomic_file(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        _pyplot().close(fig)
    return path

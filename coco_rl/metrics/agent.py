"""Agent count of a Mini-SSMB frame, read from its pixels by the renderer's colours.

A Mini-SSMB frame is 8x8 cells of :data:`~coco_rl.palette.TILE` pixels; the agent is a
triangle of :data:`~coco_rl.palette.AGENT_COLOR` (255, 40, 40) drawn over its cell. A cell
holds an agent when at least :data:`AGENT_MIN_PIXELS` (4) of its pixels lie within
:data:`AGENT_TOLERANCE` (80) grey levels of the agent colour in every channel.

Why these bars: the renderer draws 12 to 14 such pixels on every cell colour and in every
direction, and every other colour it uses (floor, wall, goal, ball and their blends) is 155
or more levels away from the agent's in some channel, so a rendered frame counts exactly
its agents. The tokenizer redraws an agent standing on the goal smaller and greener (4 to 8
such pixels): 4 pixels, a third of the rendered triangle, count its reconstructions of
real frames as one agent. An agent faded to half its colour (a prediction torn between two
cells: (128, 20, 20) on the floor) is 127 levels off and no agent.

The count depends on no model: it scores any predictor's frames, and
:func:`agent_kept` (the fraction of frames that hold exactly one agent) is the "agent
kept" column of the branch evaluation (``docs/metrics.md``).

Examples:
    >>> import torch
    >>> from coco_rl.palette import AGENT_COLOR
    >>> frames = torch.zeros(3, 3, 64, 64, dtype=torch.uint8)  # empty floor
    >>> frames[1, :, 10:12, 10:12] = torch.tensor(AGENT_COLOR, dtype=torch.uint8)[:, None, None]
    >>> frames[2] = frames[1]
    >>> frames[2, :, 50:52, 20:22] = frames[1, :, 10:12, 10:12]  # a second agent
    >>> count_agents(frames).tolist(), agent_kept(frames)
    ([0, 1, 2], 0.3333333333333333)
"""

from __future__ import annotations

import torch

from ..palette import AGENT_COLOR, TILE

__all__ = ["AGENT_TOLERANCE", "AGENT_MIN_PIXELS", "agent_cells", "count_agents", "agent_kept"]

AGENT_TOLERANCE = 80
"""Largest per-channel difference (grey levels, of 255) from the agent colour of an agent pixel."""
AGENT_MIN_PIXELS = 4
"""Agent pixels that make a cell an agent's: a third of the 12 the renderer draws at least."""


def agent_cells(frames: torch.Tensor) -> torch.Tensor:
    """Frames ``[..., 3, H, W]`` (uint8, or float in [0, 1]) -> bool ``[..., H/TILE, W/TILE]``:
    which cells hold an agent."""
    if not isinstance(frames, torch.Tensor):
        raise TypeError(f"frames must be a torch.Tensor, got {type(frames).__name__}")
    if frames.ndim < 3 or frames.shape[-3] != 3 or frames.shape[-2] % TILE or frames.shape[-1] % TILE:
        raise ValueError(f"frames must be [..., 3, H, W] RGB with H and W multiples of the {TILE}-pixel cell, "
                         f"got shape {tuple(frames.shape)}")
    if frames.dtype == torch.uint8:
        levels = frames.to(torch.int16)
    elif frames.is_floating_point():
        levels = (frames.float().clamp(0, 1) * 255).round().to(torch.int16)
    else:
        raise ValueError(f"frames must be uint8 or float in [0, 1], got dtype {frames.dtype}")
    color = torch.tensor(AGENT_COLOR, dtype=torch.int16, device=frames.device).view(3, 1, 1)
    near = ((levels - color).abs() <= AGENT_TOLERANCE).all(-3)  # (..., H, W)
    h, w = near.shape[-2:]
    cells = near.reshape(*near.shape[:-2], h // TILE, TILE, w // TILE, TILE)
    return cells.sum((-3, -1)) >= AGENT_MIN_PIXELS


def count_agents(frames: torch.Tensor) -> torch.Tensor:
    """Frames ``[..., 3, H, W]`` -> long ``[...]``: the number of cells holding an agent."""
    return agent_cells(frames).flatten(-2).sum(-1)


def agent_kept(frames: torch.Tensor) -> float:
    """The fraction of frames ``[N, 3, H, W]`` that hold exactly one agent (NaN for none)."""
    counts = count_agents(frames)
    return float((counts == 1).double().mean()) if counts.numel() else float("nan")

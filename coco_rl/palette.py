"""The colours of Mini-SSMB's MiniGrid renderer.

:mod:`coco_rl.envs.minigrid` draws every frame from these; :mod:`coco_rl.metrics.agent`
reads the agent back from the pixels with them. They live apart from the renderer so that
the metrics need not import an environment (and gymnasium / MiniGrid with it).

Examples:
    >>> from coco_rl.palette import AGENT_COLOR, TILE
    >>> AGENT_COLOR, TILE
    ((255, 40, 40), 8)
"""

from __future__ import annotations

__all__ = ["TILE", "FLOOR_COLOR", "WALL_COLOR", "GOAL_COLOR", "BALL_COLOR", "AGENT_COLOR"]

TILE = 8
"""Pixels per cell side in Mini-SSMB's 64x64 frames (8x8 cells)."""

FLOOR_COLOR = (0, 0, 0)
WALL_COLOR = (100, 100, 100)
GOAL_COLOR = (0, 200, 0)
BALL_COLOR = (60, 90, 255)
"""An obstacle: a ball of this colour drawn on the floor colour."""
AGENT_COLOR = (255, 40, 40)
"""The agent: a triangle of this colour, pointing where it faces, over its cell's colour."""

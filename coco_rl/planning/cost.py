"""``GoalImageCost``: VP²'s goal-image cost for planning with pixel rollouts.

The cost of a predicted frame is its summed squared RGB error to the goal image, both as
float in ``[0, 1]`` (uint8 frames are divided by 255; float frames are taken as already in
``[0, 1]``)::

    cost_t = sum_{c, h, w} (frame_t[c, h, w] - goal[c, h, w]) ** 2

and the cost of a plan is the sum over every predicted frame ``t = 1..T``. Lower is better
(a planner's score is ``-cost``).

``tile=k`` replaces the sharp term by a count of the ``k x k`` tiles that differ from the goal:
a tile counts when the mean of its ``3 k^2`` squared differences exceeds ``tile_threshold``, and
each counted tile adds ``3 k^2`` (as if every value in it were off by 1)::

    cost_t = 3 k^2 * #{tiles j : mean_{c, h, w in j} (frame_t - goal)^2 > tile_threshold}

A world model's small rendering errors (below the threshold) then cost nothing, where in VP²'s
sum they make a plan whose frames the model draws less exactly look worse than one it draws
exactly: on MiniGrid, CoCo's no-op and turns (exact copies) over its forward moves, wherever
the true cost is flat. For the true dynamics the count keeps which cells differ from the goal
and drops only how much of each (``k`` = the MiniGrid cell, 8 pixels).

The module is a plain :class:`torch.nn.Module` over TensorDicts, not a TorchRL transform:
``cost(rollout)`` reads ``("next", "pixels")`` ``[..., T, 3, H, W]`` from a rollout, writes
the per-step cost to ``("next", "goal_cost")`` ``[..., T, 1]`` and returns the per-step and
the whole-plan cost ``[..., 1]``. :meth:`GoalImageCost.frame_cost` scores single frames
(the planners call it step by step so that no rollout of frames is kept).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.planning import GoalImageCost
    >>> goal = torch.zeros(3, 2, 2)                                   # a black 2x2 goal
    >>> frames = torch.stack([torch.zeros(3, 2, 2), torch.full((3, 2, 2), 0.5)])   # T = 2
    >>> rollout = TensorDict({"next": {"pixels": frames}}, batch_size=[2])
    >>> per_step, total = GoalImageCost(goal)(rollout)
    >>> per_step.flatten().tolist(), total.tolist()                  # 12 values of 0.25
    ([0.0, 3.0], [3.0])
    >>> rollout["next", "goal_cost"].shape
    torch.Size([2, 1])
    >>> goal, near = torch.zeros(3, 8, 16), torch.zeros(3, 8, 16)     # two 8x8 tiles side by side
    >>> goal[0, 2:6, 10:14], near[0, 2:6, 2:6] = 1.0, 1.0             # a red square in the right / left one
    >>> noisy = goal + 0.01 * torch.randn(goal.shape)                 # rendering noise, no wrong tile
    >>> tiled = GoalImageCost(goal, tile=8, tile_threshold=0.01)
    >>> tiled.frame_cost(noisy).item(), tiled.frame_cost(near).item()  # near: both tiles, 2 x 3 x 8 x 8
    (0.0, 384.0)
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn

__all__ = ["GoalImageCost", "as_unit_float"]


def as_unit_float(frames: torch.Tensor, name: str = "frames") -> torch.Tensor:
    """``frames`` as float32 in ``[0, 1]``: uint8 divided by 255, floating point as is."""
    if frames.dtype == torch.uint8:
        return frames.to(torch.float32) / 255.0
    if frames.is_floating_point():
        return frames.to(torch.float32)
    raise TypeError(f"{name} must be uint8 (0..255) or floating point (0..1), got {frames.dtype} {tuple(frames.shape)}")


class GoalImageCost(nn.Module):
    """Summed squared RGB error between predicted frames and a goal image.

    Args:
        goal: the goal image ``[3, H, W]`` (or ``[*batch, 3, H, W]``, one goal per leading
            row), uint8 or float in ``[0, 1]``; may be set later with :meth:`set_goal` or
            passed per call.
        pixels_key: where a rollout holds its predicted frames.
        out_key: where :meth:`forward` writes the per-step cost (``None``: write nothing).
        tile: side in pixels of the tiles counted instead of the sharp error (0: VP²'s summed
            error); the frames' height and width must be multiples of it.
        tile_threshold: the mean squared difference (values in ``[0, 1]``) above which a tile
            differs from the goal's.
    """

    def __init__(
        self,
        goal: torch.Tensor | None = None,
        *,
        pixels_key: NestedKey = ("next", "pixels"),
        out_key: NestedKey | None = ("next", "goal_cost"),
        tile: int = 0,
        tile_threshold: float = 0.01,
    ):
        super().__init__()
        self.pixels_key = pixels_key
        self.out_key = out_key
        if int(tile) != tile or tile < 0:
            raise ValueError(f"tile must be a whole number of pixels >= 0 (0: VP²'s summed error), got {tile}")
        if not 0.0 <= tile_threshold < 1.0:
            raise ValueError(f"tile_threshold must be in [0, 1) (a mean squared difference of values in [0, 1]), "
                             f"got {tile_threshold}")
        self.tile = int(tile)
        self.tile_threshold = float(tile_threshold)
        self.goal: torch.Tensor | None = None
        if goal is not None:
            self.set_goal(goal)

    def max_frame_cost(self, frame: torch.Tensor) -> float:
        """An upper bound on :meth:`frame_cost` for frames shaped like ``frame`` ``[..., 3, H, W]``:
        ``3 * H * W``. Every value of a frame and a goal lies in ``[0, 1]``, so each squared
        difference is at most 1.

        Examples:
            >>> GoalImageCost().max_frame_cost(torch.zeros(5, 3, 4, 4))
            48.0
        """
        c, h, w = frame.shape[-3:]
        return float(c * h * w)

    def set_goal(self, goal: torch.Tensor) -> None:
        """Store ``goal`` (``[..., 3, H, W]``, uint8 or float) as float in ``[0, 1]``."""
        self.goal = self._check_goal(goal)

    @staticmethod
    def _check_goal(goal: torch.Tensor) -> torch.Tensor:
        if not isinstance(goal, torch.Tensor) or goal.ndim < 3 or goal.shape[-3] != 3:
            shape = tuple(goal.shape) if isinstance(goal, torch.Tensor) else type(goal).__name__
            raise ValueError(f"the goal image must be [3, H, W] (or [..., 3, H, W]), got {shape}")
        return as_unit_float(goal, "the goal image")

    def _goal(self, goal: torch.Tensor | None) -> torch.Tensor:
        if goal is not None:
            return self._check_goal(goal)
        if self.goal is None:
            raise ValueError("GoalImageCost has no goal: pass goal=, or call set_goal(image [3, H, W])")
        return self.goal

    def frame_cost(self, frames: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        """Cost ``[..., 1]`` of frames ``[..., 3, H, W]``; the goal broadcasts against ``...``."""
        g = self._goal(goal)
        if frames.ndim < 3 or tuple(frames.shape[-3:]) != tuple(g.shape[-3:]):
            raise ValueError(
                f"frames {tuple(frames.shape)} do not end in the goal's image shape {tuple(g.shape[-3:])} (3, H, W)"
            )
        x = as_unit_float(frames, "predicted frames")
        g = g.to(x.device)
        try:
            torch.broadcast_shapes(x.shape, g.shape)
        except RuntimeError:
            raise ValueError(
                f"the goal {tuple(g.shape)} does not broadcast against the frames {tuple(frames.shape)}"
            ) from None
        diff = x - g
        cost = diff.square().sum(dim=(-3, -2, -1)) if not self.tile else self._tile_count(diff.square())
        return cost.unsqueeze(-1)

    def _tile_count(self, sq: torch.Tensor) -> torch.Tensor:
        """``sq`` ``[..., 3, H, W]`` squared differences -> ``[...]``: ``3 k^2`` per tile whose mean exceeds the threshold."""
        k = self.tile
        c, h, w = sq.shape[-3:]
        if h % k or w % k:
            raise ValueError(f"frames of {h}x{w} pixels do not split into tiles of {k}x{k} (tile={k})")
        tiles = sq.reshape(*sq.shape[:-2], h // k, k, w // k, k).mean(dim=(-5, -3, -1))  # (..., 3, H/k, k, W/k, k) -> (..., H/k, W/k)
        differ = (tiles > self.tile_threshold).sum(dim=(-2, -1))
        return differ.to(sq.dtype) * float(c * k * k)

    def forward(
        self, rollout: TensorDictBase, goal: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step cost ``[..., T, 1]`` and plan cost ``[..., 1]`` of a rollout.

        ``rollout[pixels_key]`` is ``[..., T, 3, H, W]``; a goal ``[*batch, 3, H, W]`` is
        matched against the leading dims ``...`` (the time dim ``T`` is added to it).
        """
        frames = rollout.get(self.pixels_key, None)
        if frames is None:
            raise KeyError(f"the rollout has no {self.pixels_key!r} entry (predicted frames [..., T, 3, H, W])")
        if frames.ndim < 4:
            raise ValueError(f"rollout frames must be [..., T, 3, H, W], got {tuple(frames.shape)}")
        g = self._goal(goal)
        per_step = self.frame_cost(frames, g.unsqueeze(-4))
        if self.out_key is not None:
            rollout.set(self.out_key, per_step)
        return per_step, per_step.sum(dim=-2)

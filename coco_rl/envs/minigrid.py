"""A procedurally generated 8x8 MiniGrid family with a mirror-exact 64x64 renderer.

Why a renderer of our own: MiniGrid's tile renderer draws grid lines on the top and left
edges of every tile only, so the horizontal flip of a frame is not the frame of the
mirrored state. ASC2 and the mirror transform need that identity to hold pixel for
pixel. Here every tile sprite is built on a sampling grid symmetric about the tile
centre and then symmetrised; west-facing sprites are the flips of east-facing ones and
north/south sprites are mirror-symmetric, so ``flip_w(render(s)) == render(mirror(s))``.

The layout generator samples every wall segment, obstacle, goal and agent position
uniformly over the admissible cells and the direction uniformly over the four, a
distribution that is invariant under the horizontal mirror: mirrored states are in
distribution.

Examples:
    >>> import numpy as np
    >>> from coco_rl.envs.minigrid import CoCoMiniGridEnv, mirror_state, render_state
    >>> env = CoCoMiniGridEnv()
    >>> _ = env.reset(seed=0)
    >>> frame = env.render()
    >>> frame.shape, frame.dtype
    ((64, 64, 3), dtype('uint8'))
    >>> s = env.get_state()
    >>> bool((render_state(mirror_state(s)) == frame[:, ::-1]).all())
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from minigrid.core.actions import Actions
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Goal, Wall
from minigrid.minigrid_env import MiniGridEnv

from ..palette import AGENT_COLOR, BALL_COLOR, FLOOR_COLOR, GOAL_COLOR, WALL_COLOR

__all__ = [
    "CoCoMiniGridEnv",
    "MiniGridState",
    "render_state",
    "mirror_state",
    "next_state",
    "forward_blocked",
    "MINIGRID_ACTIONS",
    "ENV_ID",
    "FLOOR",
    "WALL",
    "GOAL",
    "OBSTACLE",
]

ENV_ID = "CoCoMiniGrid-8x8-v0"

# cell codes of a layout array [H, W] indexed [y, x]
FLOOR, WALL, GOAL, OBSTACLE = 0, 1, 2, 3
# algebra index (left, right, forward, noop) -> MiniGrid action; MiniGrid's `done` is a no-op
MINIGRID_ACTIONS = (int(Actions.left), int(Actions.right), int(Actions.forward), int(Actions.done))
# MiniGrid directions: 0 east (+x), 1 south (+y), 2 west, 3 north
_DIR_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))
_MIRROR_DIR = (2, 1, 0, 3)

_COLORS = {
    FLOOR: FLOOR_COLOR,
    WALL: WALL_COLOR,
    GOAL: GOAL_COLOR,
    OBSTACLE: FLOOR_COLOR,  # an obstacle is a ball drawn on the floor
}
# MiniGrid object type -> cell code (any other object is drawn as a wall)
_CELL_CODES = {"wall": WALL, "goal": GOAL, "ball": OBSTACLE}


@dataclass
class MiniGridState:
    """Everything that determines a frame and the dynamics: layout, agent position and direction."""

    layout: np.ndarray  # (H, W) uint8 cell codes, [y, x]
    agent_pos: tuple[int, int]  # (x, y)
    agent_dir: int  # 0 east, 1 south, 2 west, 3 north


# ------------------------------------------------------------------ rendering
def _coverage(tile: int, inside, samples: int = 4) -> np.ndarray:
    """Fraction of each pixel covered by a shape, on a grid symmetric about the tile centre."""
    offs = (np.arange(samples) + 0.5) / samples
    coords = (np.arange(tile)[:, None] + offs[None, :]).reshape(-1) / tile  # (tile*samples,)
    y, x = np.meshgrid(coords, coords, indexing="ij")
    cov = inside(x, y).astype(np.float64)
    return cov.reshape(tile, samples, tile, samples).mean(axis=(1, 3))


def _in_circle(cx, cy, r):
    return lambda x, y: (x - cx) ** 2 + (y - cy) ** 2 <= r * r


def _in_east_triangle(x, y):
    # vertices (0.12, 0.19), (0.87, 0.5), (0.12, 0.81): pointing towards +x
    p = ((0.12, 0.19), (0.87, 0.50), (0.12, 0.81))

    def side(a, b):
        return (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])

    s1, s2, s3 = side(p[0], p[1]), side(p[1], p[2]), side(p[2], p[0])
    return ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))


def _blend(bg: np.ndarray, color, cov: np.ndarray) -> np.ndarray:
    out = bg.astype(np.float64) * (1 - cov[..., None]) + np.asarray(color, np.float64) * cov[..., None]
    return np.rint(out).astype(np.uint8)


def _build_sprites(tile: int) -> np.ndarray:
    """Sprites ``[code * 5 + (dir + 1 or 0), tile, tile, 3]`` for every cell and agent direction."""
    ball = _coverage(tile, _in_circle(0.5, 0.5, 0.31))
    ball = (ball + ball[:, ::-1]) / 2  # exact mirror symmetry regardless of float rounding
    tri = _coverage(tile, _in_east_triangle)
    tri = (tri + tri[::-1, :]) / 2  # east sprite symmetric top/bottom -> north/south symmetric left/right
    sprites = np.zeros((4 * 5, tile, tile, 3), np.uint8)
    for code, color in _COLORS.items():
        base = np.empty((tile, tile, 3), np.uint8)
        base[:] = color
        if code == OBSTACLE:
            base = _blend(base, BALL_COLOR, ball)
        sprites[code * 5] = base
        east = _blend(base, AGENT_COLOR, tri)
        # image rows grow with +y (south): rot90 counter-clockwise turns east into north
        sprites[code * 5 + 1 + 0] = east
        sprites[code * 5 + 1 + 1] = np.rot90(east, k=-1)  # south
        sprites[code * 5 + 1 + 2] = east[:, ::-1]  # west
        sprites[code * 5 + 1 + 3] = np.rot90(east, k=1)  # north
    return sprites


_SPRITES: dict[int, np.ndarray] = {}


def render_state(state: MiniGridState, tile: int = 8) -> np.ndarray:
    """Render a state as an ``(H*tile, W*tile, 3)`` uint8 RGB frame."""
    if tile not in _SPRITES:
        _SPRITES[tile] = _build_sprites(tile)
    layout = state.layout
    ids = layout.astype(np.intp) * 5  # (H, W)
    x, y = state.agent_pos
    ids[y, x] += 1 + state.agent_dir
    h, w = layout.shape
    tiles = _SPRITES[tile][ids]  # (H, W, tile, tile, 3)
    return np.ascontiguousarray(tiles.transpose(0, 2, 1, 3, 4).reshape(h * tile, w * tile, 3))


# ----------------------------------------------------------- state algebra
def mirror_state(state: MiniGridState) -> MiniGridState:
    """The state reflected about the vertical axis: layout flipped in x, east <-> west."""
    w = state.layout.shape[1]
    x, y = state.agent_pos
    return MiniGridState(
        layout=np.ascontiguousarray(state.layout[:, ::-1]),
        agent_pos=(w - 1 - x, y),
        agent_dir=_MIRROR_DIR[state.agent_dir],
    )


def forward_blocked(state: MiniGridState) -> bool:
    dx, dy = _DIR_VEC[state.agent_dir]
    x, y = state.agent_pos
    return int(state.layout[y + dy, x + dx]) in (WALL, OBSTACLE)


def next_state(state: MiniGridState, action: int) -> MiniGridState:
    """The successor under algebra action ``action`` (0 left, 1 right, 2 forward, 3 noop).

    Matches ``MiniGridEnv.step`` for these actions (a test checks this); computing it
    directly lets the dataset generator record every branch without copying the env.
    """
    d, (x, y) = state.agent_dir, state.agent_pos
    if action == 0:
        d = (d - 1) % 4
    elif action == 1:
        d = (d + 1) % 4
    elif action == 2:
        if not forward_blocked(state):
            dx, dy = _DIR_VEC[d]
            x, y = x + dx, y + dy
    elif action != 3:
        raise ValueError(f"action must be in 0..3 (left, right, forward, noop), got {action}")
    return MiniGridState(state.layout, (x, y), d)


# ------------------------------------------------------------------- the env
class CoCoMiniGridEnv(MiniGridEnv):
    """8x8 MiniGrid rooms: outer wall, random interior wall segments and ball obstacles,
    a goal, and a random agent pose. ``render()`` returns mirror-exact 64x64 RGB frames.

    The episode ends (terminated) when the agent steps onto the goal, or is truncated
    after ``max_steps``.
    """

    def __init__(
        self,
        size: int = 8,
        max_steps: int = 64,
        max_walls: int = 2,
        max_obstacles: int = 3,
        tile: int = 8,
        render_mode: str | None = "rgb_array",
        **kwargs,
    ):
        if size < 5:
            raise ValueError(f"size must be at least 5 (walls plus a 3x3 interior), got {size}")
        self.max_walls = max_walls
        self.max_obstacles = max_obstacles
        self.render_tile = tile
        self._has_room = False
        self._layout_cache: tuple | None = None  # (grid size, cells, codes) of the last read
        super().__init__(
            mission_space=MissionSpace(mission_func=self._mission),
            grid_size=size,
            max_steps=max_steps,
            see_through_walls=True,
            render_mode=render_mode,
            **kwargs,
        )

    @staticmethod
    def _mission() -> str:
        return "get to the green goal square"

    # MiniGrid calls this on every reset
    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        for _ in range(self._rand_int(0, self.max_walls + 1)):
            length = self._rand_int(2, min(4, width - 3) + 1)
            if self._rand_bool():  # horizontal
                x0, y = self._rand_int(1, width - 1 - length + 1), self._rand_int(1, height - 1)
                for x in range(x0, x0 + length):
                    self.grid.set(x, y, Wall())
            else:
                x, y0 = self._rand_int(1, width - 1), self._rand_int(1, height - 1 - length + 1)
                for y in range(y0, y0 + length):
                    self.grid.set(x, y, Wall())
        for _ in range(self._rand_int(0, self.max_obstacles + 1)):
            self.place_obj(Ball("blue"), max_tries=1000)
        self.place_obj(Goal(), max_tries=1000)
        self.place_agent(max_tries=1000)  # uniform free cell and direction
        self.mission = self._mission()
        self._has_room = True

    # ------------------------------------------------------------- state API
    @property
    def layout(self) -> np.ndarray:
        """The cell codes ``[y, x]`` of what ``self.grid`` holds now (FLOOR, WALL, GOAL, OBSTACLE).

        MiniGrid code edits ``env.grid`` directly (custom rooms, wrappers, pickup / drop), so
        a layout cached at reset would show a stale room while the dynamics use the new one.
        The codes are recomputed whenever the grid holds other objects than at the last
        read (an identity test on its cells, well under 1 us; recomputing costs about 5 us).
        An object changed in place keeps its code: only its type matters, and MiniGrid
        objects do not change type. Objects other than balls and goals are drawn as walls.
        """
        if not self._has_room:
            raise RuntimeError("call reset() before reading the layout")
        grid = self.grid
        cells, key = grid.grid, (grid.width, grid.height)
        cached = self._layout_cache
        # list == tests identity first and MiniGrid objects keep object.__eq__ (identity), so
        # this is an identity test; the cache holds the cells, so no new object reuses their ids
        if cached is None or cached[0] != key or cells != cached[1]:
            codes = [0 if c is None else _CELL_CODES.get(c.type, WALL) for c in cells]
            layout = np.array(codes, np.uint8).reshape(grid.height, grid.width)
            layout.flags.writeable = False  # shared by later reads; get_state() copies
            cached = self._layout_cache = (key, list(cells), layout)
        return cached[2]

    def get_state(self) -> MiniGridState:
        x, y = self.agent_pos
        return MiniGridState(self.layout.copy(), (int(x), int(y)), int(self.agent_dir))

    def set_state(self, state: MiniGridState) -> None:
        """Rebuild the room from a state (layout, agent pose); the step counter is kept."""
        layout = np.asarray(state.layout, np.uint8)
        if layout.shape != (self.height, self.width):
            raise ValueError(f"layout shape {layout.shape} != grid ({self.height}, {self.width})")
        self.grid = Grid(self.width, self.height)
        make = {WALL: Wall, GOAL: Goal, OBSTACLE: lambda: Ball("blue")}
        for y, x in zip(*np.nonzero(layout)):
            self.grid.set(int(x), int(y), make[int(layout[y, x])]())
        self.agent_pos = tuple(int(v) for v in state.agent_pos)
        self.agent_dir = int(state.agent_dir)
        self._has_room = True
        if self.carrying is None and not hasattr(self, "step_count"):
            self.step_count = 0

    def get_frame(self, highlight: bool = True, tile_size: int = 8, agent_pov: bool = False):
        # MiniGrid's render() calls this; our renderer ignores highlight / pov by design
        return render_state(self.get_state(), self.render_tile)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="coco_rl.envs.minigrid:CoCoMiniGridEnv")

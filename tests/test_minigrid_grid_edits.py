"""Frames show what ``env.grid`` holds after code edits it (custom rooms, wrappers)."""

import gymnasium as gym
import numpy as np
from minigrid.core.constants import COLORS
from minigrid.core.grid import Grid
from minigrid.core.world_object import Ball, Wall

from coco_rl.envs.minigrid import ENV_ID, forward_blocked

TILE = 8
FLOOR_RGB = np.zeros(3, np.uint8)  # MiniGrid's empty floor is black
WALL_RGB = np.array(COLORS[Wall().color], np.uint8)  # MiniGrid's wall colour (grey)


def tile(frame, x, y):
    return frame[y * TILE : (y + 1) * TILE, x * TILE : (x + 1) * TILE]


def uniform(frame, x, y, rgb):
    return bool((tile(frame, x, y) == rgb).all())


def test_wall_put_and_removed_after_reset_shows_in_frame_and_dynamics():
    env = gym.make(ENV_ID)
    env.reset(seed=3)
    room = env.unwrapped
    ax, ay = room.agent_pos
    dx, dy = room.dir_vec
    front = (int(ax + dx), int(ay + dy))
    if room.grid.get(*front) is not None:  # make the cell in front of the agent free first
        room.grid.set(*front, None)
    frame = env.render()
    assert uniform(frame, *front, FLOOR_RGB)

    room.grid.set(*front, Wall())  # MiniGrid's own way to edit a room
    frame = env.render()
    assert uniform(frame, *front, WALL_RGB)
    assert forward_blocked(room.get_state())
    env.step(room.actions.forward)  # MiniGrid's dynamics see the wall: the agent stays
    assert tuple(room.agent_pos) == (ax, ay)
    assert uniform(env.render(), *front, WALL_RGB)

    room.grid.set(*front, None)
    frame = env.render()
    assert uniform(frame, *front, FLOOR_RGB)
    assert not forward_blocked(room.get_state())
    # the outer wall is walls, and removing one of them shows floor too
    assert uniform(frame, 0, 3, WALL_RGB)
    room.grid.set(0, 3, None)
    assert uniform(env.render(), 0, 3, FLOOR_RGB)


def test_replaced_grid_and_swapped_objects_are_drawn():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    room = env.unwrapped
    w, h = room.width, room.height
    grid = Grid(w, h)  # a custom room, as a wrapper would build it
    grid.wall_rect(0, 0, w, h)
    room.grid = grid
    ax, ay = room.agent_pos
    frame = env.render()
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            if (x, y) != (ax, ay):
                assert uniform(frame, x, y, FLOOR_RGB), (x, y)
    x, y = (1 if ax != 1 else 2), (1 if ay != 1 else 2)  # an interior cell off the agent
    grid.set(x, y, Ball("blue"))
    before = tile(env.render(), x, y).copy()
    assert not (before == FLOOR_RGB).all()  # a ball is drawn
    grid.set(x, y, Wall())  # same cell, other object
    assert uniform(env.render(), x, y, WALL_RGB)

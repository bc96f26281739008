import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from minigrid.minigrid_env import MiniGridEnv
from torchrl.envs.utils import check_env_specs

from coco_rl.actions import MINIGRID
from coco_rl.envs import ENV_ID, CoCoMiniGridEnv, MiniGridPixelEnv, mirror_state, next_state, render_state
from coco_rl.envs.minigrid import MINIGRID_ACTIONS, OBSTACLE, WALL, forward_blocked


def visited_states(n_states, seed=0):
    """States reached by resets and random walks: varied poses, walls, goals."""
    env = CoCoMiniGridEnv()
    rng = np.random.default_rng(seed)
    states, ep = [], 0
    while len(states) < n_states:
        env.reset(seed=seed * 100_000 + ep)
        ep += 1
        for _ in range(12):
            states.append(env.get_state())
            _, _, term, trunc, _ = env.step(MINIGRID_ACTIONS[int(rng.integers(0, 4))])
            if term or trunc:
                break
    return states[:n_states]


def test_render_shape_and_registered_id():
    env = gym.make(ENV_ID)
    env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    assert isinstance(env.unwrapped, MiniGridEnv)


def test_mirror_exact_for_all_states_and_actions():
    states = visited_states(1200)
    for s in states:
        frame = render_state(s)
        m = mirror_state(s)
        assert np.array_equal(render_state(m), frame[:, ::-1])
        for a in range(MINIGRID.n):
            b = MINIGRID.mirror[a]
            lhs = render_state(next_state(s, a))[:, ::-1]
            rhs = render_state(next_state(m, b))
            assert np.array_equal(lhs, rhs), (s, a)
        # mirroring twice is the identity
        mm = mirror_state(m)
        assert np.array_equal(mm.layout, s.layout) and mm.agent_pos == s.agent_pos and mm.agent_dir == s.agent_dir


def test_stock_minigrid_renderer_is_not_mirror_exact():
    """The reason the env renders itself: MiniGrid's tiles draw lines on two edges only."""
    env = CoCoMiniGridEnv()
    env.reset(seed=0)
    stock = MiniGridEnv.get_full_render(env, highlight=False, tile_size=8)
    env.set_state(mirror_state(env.get_state()))
    stock_mirrored = MiniGridEnv.get_full_render(env, highlight=False, tile_size=8)
    assert not np.array_equal(stock[:, ::-1], stock_mirrored)


def test_next_state_matches_minigrid_step():
    env = CoCoMiniGridEnv()
    for s in visited_states(300, seed=1):
        env.set_state(s)
        for a in range(MINIGRID.n):
            e = copy.deepcopy(env)
            e.step(MINIGRID_ACTIONS[a])
            expected = next_state(s, a)
            assert tuple(int(v) for v in e.agent_pos) == expected.agent_pos
            assert e.agent_dir == expected.agent_dir
            assert np.array_equal(e.render(), render_state(expected))


def test_set_state_roundtrip_and_bad_layout():
    env = CoCoMiniGridEnv()
    env.reset(seed=5)
    s = env.get_state()
    other = CoCoMiniGridEnv()
    other.reset(seed=6)
    other.set_state(s)
    assert np.array_equal(other.render(), env.render())
    with pytest.raises(ValueError, match="layout shape"):
        other.set_state(type(s)(np.zeros((5, 5), np.uint8), (1, 1), 0))


def test_layout_distribution_is_mirror_symmetric():
    env = CoCoMiniGridEnv()
    left = right = east = west = 0
    for ep in range(3000):
        env.reset(seed=10_000 + ep)
        lay = env.layout[1:-1, 1:-1]
        blocked = (lay == WALL) | (lay == OBSTACLE)
        left += int(blocked[:, :3].sum())
        right += int(blocked[:, 3:].sum())
        east += env.agent_dir == 0
        west += env.agent_dir == 2
    assert abs(left - right) / (left + right) < 0.05, (left, right)
    assert abs(east - west) / (east + west) < 0.1, (east, west)


def test_forward_blocked_by_walls():
    env = CoCoMiniGridEnv()
    env.reset(seed=0)
    s = env.get_state()
    s.agent_pos, s.agent_dir = (1, 1), 2  # facing the west outer wall
    assert forward_blocked(s)
    assert next_state(s, 2).agent_pos == (1, 1)


def test_torchrl_wrapper_specs_and_errors():
    env = MiniGridPixelEnv()
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["pixels"].shape == (3, 64, 64) and td["pixels"].dtype == torch.uint8
    td["action"] = torch.tensor([1, 1, 0, 0])
    with pytest.raises(ValueError, match="not one-hot"):
        env.step(td)
    # seeding makes resets reproducible
    env.set_seed(7)
    a = env.reset()["pixels"]
    env.set_seed(7)
    assert torch.equal(env.reset()["pixels"], a)
    # channels-first pixels are the rendered frame
    assert torch.equal(env.reset()["pixels"].permute(1, 2, 0), torch.from_numpy(env.env.render()))

"""The agent count (coco_rl.metrics.agent) on rendered frames, and the branch evaluation's
agent-kept and forward-split columns on the reference predictors, with the expected values
worked out from the states and the dataset's entries."""

import math

import numpy as np
import pytest
import torch

from coco_rl.envs.minigrid import FLOOR, GOAL, OBSTACLE, WALL, MiniGridState, next_state, render_state
from coco_rl.evaluation import branch
from coco_rl.evaluation.references import SimulatorPredictor, action_blind_predictor, copy_predictor
from coco_rl.metrics import evaluate_controllability
from coco_rl.metrics.agent import agent_cells, agent_kept, count_agents
from coco_rl.palette import TILE


def _room() -> np.ndarray:
    """An 8x8 room: outer wall, floor inside."""
    layout = np.full((8, 8), FLOOR, np.uint8)
    layout[0, :] = layout[-1, :] = layout[:, 0] = layout[:, -1] = WALL
    return layout


def _frame(state: MiniGridState) -> torch.Tensor:
    return torch.from_numpy(render_state(state).transpose(2, 0, 1).copy())  # (3, 64, 64)


def _tile(frame: torch.Tensor, x: int, y: int) -> torch.Tensor:
    return frame[:, y * TILE:(y + 1) * TILE, x * TILE:(x + 1) * TILE]


def test_a_rendered_agent_counts_once_on_every_cell_colour_and_direction():
    for code in (FLOOR, WALL, GOAL, OBSTACLE):
        layout = _room()
        layout[3, 4] = code
        for d in range(4):
            cells = agent_cells(_frame(MiniGridState(layout, (4, 3), d)))
            assert cells.shape == (8, 8)
            assert cells.nonzero().tolist() == [[3, 4]], (code, d)


def test_frames_without_the_agent_or_with_two_count_zero_and_two():
    layout = _room()
    layout[2, 2], layout[5, 5], layout[2, 5] = GOAL, OBSTACLE, WALL
    frame = _frame(MiniGridState(layout, (3, 4), 1))
    elsewhere = _frame(MiniGridState(layout, (6, 6), 2))
    erased = frame.clone()  # the agent's cell drawn as the floor it stands on
    _tile(erased, 3, 4)[:] = _tile(elsewhere, 3, 4)
    doubled = frame.clone()  # a second agent pasted from the other frame
    _tile(doubled, 6, 6)[:] = _tile(elsewhere, 6, 6)
    frames = torch.stack([frame, erased, doubled])
    assert count_agents(frames).tolist() == [1, 0, 2]
    assert count_agents(frames.float() / 255).tolist() == [1, 0, 2]  # float frames in [0, 1] alike
    assert agent_kept(frames) == pytest.approx(1 / 3)


def test_a_faded_agent_is_no_agent():
    layout = _room()
    frame = _frame(MiniGridState(layout, (3, 3), 0))
    faded = frame.clone()
    # half the agent colour over the black floor: (128, 20, 20), 127 levels off in red
    _tile(faded, 3, 3)[:] = (_tile(frame, 3, 3).float() * 0.5).round().to(torch.uint8)
    assert count_agents(torch.stack([frame, faded])).tolist() == [1, 0]


def test_the_agent_count_names_bad_frames():
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, H, W\].*\(3, 60, 64\)"):
        count_agents(torch.zeros(3, 60, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="int64"):
        count_agents(torch.zeros(3, 64, 64, dtype=torch.long))
    assert math.isnan(agent_kept(torch.zeros(0, 3, 64, 64, dtype=torch.uint8)))  # no frames


class _Eraser:
    """Privileged: the simulator's frame with the agent moved into the corner wall and that
    corner drawn as the wall beside it, i.e. the room without its agent, for every action."""

    privileged = True

    def __call__(self, context, actions):
        frames = []
        for layout in context["state", "layout"].numpy():
            frame = _frame(MiniGridState(layout, (0, 0), 0))
            _tile(frame, 0, 0)[:] = _tile(frame, 1, 0)
            frames.append(frame)
        return torch.stack(frames)[:, None]


def _split_counts(test):
    blocked = test.data["blocked"][:]
    action = test.data["action"][:]
    action = action.argmax(-1) if action.ndim > 1 else action
    return blocked, action


def test_the_simulator_keeps_the_agent_and_moves_right_on_both_kinds_of_forward(ssmb_test):
    table = evaluate_controllability(SimulatorPredictor(), ssmb_test, progress=False)
    blocked, _ = _split_counts(ssmb_test)
    assert 0 < int(blocked.sum()) < len(ssmb_test)  # both kinds are there
    assert table["n_forward_blocked"] == int(blocked.sum())
    assert table["n_forward_free"] == int((~blocked).sum())
    assert table["ARC_forward_free"] == table["ARC_forward_blocked"] == 1.0
    assert table["agent_kept_per_action"] == {"left": 1.0, "right": 1.0, "forward": 1.0, "noop": 1.0}
    assert table["agent_kept_min"] == 1.0


def test_copy_is_right_exactly_on_the_blocked_forward_moves(ssmb_test):
    # blocked: the true forward frame is s_t itself, and the turns differ from it; free: the
    # forward frame redraws two cells, a turn one, so s_t is nearer a turn
    table = evaluate_controllability(copy_predictor, ssmb_test, progress=False)
    assert table["ARC_forward_blocked"] == 1.0
    assert table["ARC_forward_free"] == 0.0
    assert table["agent_kept_min"] == 1.0


def test_action_blind_is_right_where_the_factual_move_ends_where_forward_does(ssmb_test):
    # the factual next frame is the forward branch after a forward move, and also after a
    # noop when forward is blocked (both leave s_t); after a turn it is a turn's frame
    table = evaluate_controllability(action_blind_predictor, ssmb_test, progress=False)
    blocked, action = _split_counts(ssmb_test)
    forward, noop = action == 2, action == 3
    assert table["ARC_forward_free"] == pytest.approx(float(forward[~blocked].double().mean()))
    assert table["ARC_forward_blocked"] == pytest.approx(float((forward | noop)[blocked].double().mean()))
    assert table["agent_kept_min"] == 1.0


def test_a_predictor_that_loses_the_agent_keeps_none(ssmb_test):
    table = evaluate_controllability(_Eraser(), ssmb_test, indices=torch.arange(40), progress=False)
    assert table["agent_kept_per_action"] == {"left": 0.0, "right": 0.0, "forward": 0.0, "noop": 0.0}
    assert table["agent_kept_min"] == 0.0


def test_the_simulator_frames_are_the_stored_branches(ssmb_test):
    """What the simulator reference and the tokenizer ceiling start from."""
    idx = torch.arange(0, len(ssmb_test), 37)
    batch = ssmb_test.branch_batch(idx)
    for a in range(4):
        onehot = torch.zeros(len(idx), 1, 4, dtype=torch.long)
        onehot[..., a] = 1
        assert torch.equal(SimulatorPredictor()(batch, onehot)[:, 0], batch["branches", "pixels"][:, a])
    state = MiniGridState(batch["state", "layout"][0].numpy(), tuple(batch["state", "agent_pos"][0].tolist()),
                          int(batch["state", "agent_dir"][0]))
    assert torch.equal(_frame(next_state(state, 2)), batch["branches", "pixels"][0, 2])


def test_grid_rows_are_half_blocked_forward_moves(ssmb_test):
    blocked = ssmb_test.data["blocked"][:]
    rows = branch.grid_indices(ssmb_test, 6)
    assert rows.tolist() == sorted(rows.tolist()) and len(set(rows.tolist())) == 6
    assert int(blocked[rows].sum()) == 3
    assert torch.equal(rows, branch.grid_indices(ssmb_test, 6))  # deterministic
    # three rows spread evenly over each kind: its first, middle (rounded) and last state
    b, f = blocked.nonzero().flatten(), (~blocked).nonzero().flatten()

    def spread(states):
        return [int(states[0]), int(states[round((len(states) - 1) / 2)]), int(states[-1])]

    assert rows.tolist() == sorted(spread(b) + spread(f))
    assert int(blocked[branch.grid_indices(ssmb_test, 1)].sum()) == 0  # one row: a free state
    pool = b[:2]  # two blocked states only: they fill the rows
    assert branch.grid_indices(ssmb_test, 4, pool).tolist() == pool.tolist()

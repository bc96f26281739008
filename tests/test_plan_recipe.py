"""Goal-image planning: the MiniGrid goal task, the true-simulator env, closed-loop MPC, the
recipe ``recipes/plan_worldmodel.py`` (the planning study's cells and report: tests/test_study.py).

Expected values come from hand-made rooms and brute force, not from the code under test.
"""

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from coco_rl.data import MiniSSMB
from coco_rl.envs import MiniGridStateEnv
from coco_rl.envs.minigrid import GOAL, WALL, CoCoMiniGridEnv, MiniGridState, next_state, render_state
from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint
from coco_rl.planning import ExhaustivePlanner, GoalImageCost
from coco_rl.planning.minigrid_goal import MiniGridGoalConfig, MiniGridGoalTask, pose_distances, shortest_path
from coco_rl.planning.mpc import PlannerAgent, run_episode, simulator_start
from coco_rl.planning.recipe import parse_plan_args, run_planning

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "plan_worldmodel.py"
PNG = b"\x89PNG\r\n\x1a\n"
LEFT, RIGHT, FORWARD, NOOP = range(4)


def empty_room(size: int = 8) -> np.ndarray:
    layout = np.zeros((size, size), np.uint8)
    layout[0] = layout[-1] = layout[:, 0] = layout[:, -1] = WALL
    return layout


def pose(s: MiniGridState):
    return (*s.agent_pos, s.agent_dir)


def image(s: MiniGridState) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(render_state(s).transpose(2, 0, 1)))


# ---------------------------------------------------------------------------- the task
def test_bfs_distances_in_an_empty_room_by_hand():
    d = pose_distances(empty_room(), (3, 3, 0))  # facing east in the middle
    assert d[(3, 3, 0)] == 0
    assert d[(3, 3, 1)] == d[(3, 3, 3)] == 1  # one turn either way: turning-only goals are 1-2 moves
    assert d[(3, 3, 2)] == 2  # about-face
    assert d[(4, 3, 0)] == 1 and d[(6, 3, 0)] == 3  # straight ahead: one move per cell
    assert d[(3, 5, 1)] == 3  # right, forward, forward
    assert d[(1, 3, 2)] == 4  # two turns, two cells back
    assert d[(6, 6, 1)] == 7  # three east, turn right, three south
    blocked = empty_room()
    blocked[3, 4] = WALL  # a wall right ahead: (5, 3) facing east now needs a detour through row 2 (or 4):
    # L (3,3,N), F (3,2), R (3,2,E), F (4,2), F (5,2), R (5,2,S), F (5,3,S), L (5,3,E): 8 moves
    assert pose_distances(blocked, (3, 3, 0))[(5, 3, 0)] == 8
    assert brute_force_distance(blocked, (3, 3, 0), (5, 3, 0), 8) == 8


def brute_force_distance(layout, start, goal, limit):
    for k in range(limit + 1):
        for seq in itertools.product((LEFT, RIGHT, FORWARD), repeat=k):
            s = MiniGridState(layout, start[:2], start[2])
            for a in seq:
                s = next_state(s, a)
            if pose(s) == tuple(goal):
                return k
    return None


@pytest.fixture(scope="module")
def task():
    return MiniGridGoalTask(MiniGridGoalConfig(episodes=4, seed=0, train_seeds=300))


def test_goals_are_exactly_their_distance_away_and_off_the_goal_tile(task):
    for ep in task:
        assert 3 <= ep.distance <= 8 and ep.step_limit == 2 * ep.distance
        # the stored path reaches the goal in exactly `distance` moves, never on the GOAL tile
        s = ep.start
        assert s.layout[s.agent_pos[1], s.agent_pos[0]] != GOAL
        for a in ep.path:
            s = next_state(s, a)
            assert s.layout[s.agent_pos[1], s.agent_pos[0]] != GOAL
        assert len(ep.path) == ep.distance and pose(s) == pose(ep.goal)
        # and no shorter sequence of moves reaches it (brute force over every sequence)
        assert brute_force_distance(ep.start.layout, pose(ep.start), pose(ep.goal), ep.distance) == ep.distance
        assert torch.equal(ep.goal_image, image(ep.goal))
        assert ep.layout_seed % 2 == 1  # a Mini-SSMB test-split seed


def test_episodes_are_seeded_and_prefix_stable(task):
    again = MiniGridGoalTask(MiniGridGoalConfig(episodes=2, seed=0, train_seeds=300))
    for i in range(2):
        a, b = task.episode(i), again.episode(i)
        assert (a.layout_seed, pose(a.start), pose(a.goal)) == (b.layout_seed, pose(b.start), pose(b.goal))
    other = MiniGridGoalTask(MiniGridGoalConfig(episodes=2, seed=1, train_seeds=300))
    assert [e.layout_seed for e in other] != [task.episode(i).layout_seed for i in range(2)]


def test_rooms_are_held_out_from_the_training_split(ssmb_root):
    train = MiniSSMB(ssmb_root, "train")
    layouts = {bytes(x.numpy().tobytes()) for x in train.data["state", "layout"]}
    task = MiniGridGoalTask(MiniGridGoalConfig(episodes=6, seed=0, data=str(ssmb_root)))
    assert task.train_keys  # read from the folder
    for ep in task:
        assert ep.start.layout.tobytes() not in layouts
        # the room is the generator's for that seed (the test split's generator)
        env = CoCoMiniGridEnv()
        env.reset(seed=ep.layout_seed)
        assert np.array_equal(env.get_state().layout, ep.start.layout) and pose(env.get_state()) == pose(ep.start)


# ------------------------------------------------------------------ the simulator env
def test_simulator_env_passes_check_env_specs_and_matches_next_state():
    env = MiniGridStateEnv()
    check_env_specs(env, seed=0)
    rooms = CoCoMiniGridEnv()
    states = []
    for seed in range(6):
        rooms.reset(seed=seed)
        states.append(rooms.get_state())
    start = env.start(states).reshape(2, 3)  # any leading batch shape
    for a in range(4):
        td = start.clone()
        td["action"] = torch.nn.functional.one_hot(torch.full((2, 3), a), 4)
        out = env.step(td)["next"]
        assert out.batch_size == (2, 3) and out["pixels"].shape == (2, 3, 3, 64, 64)
        for i, s in enumerate(states):
            want = next_state(s, a)
            row = out[i // 3, i % 3]
            assert tuple(row["agent_pos"].tolist()) == want.agent_pos and int(row["agent_dir"]) == want.agent_dir
            assert torch.equal(row["pixels"], image(want))
    # the planners' stride-0 candidates: an expanded start steps like a copied one
    expanded = env.start(states[0]).unsqueeze(0).expand(5)
    expanded["action"] = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 3, 2]), 4)
    out = env.step(expanded)["next"]
    assert [int(d) for d in out["agent_dir"].flatten()] == [next_state(states[0], a).agent_dir for a in (0, 1, 2, 3, 2)]


def test_exhaustive_planner_on_the_simulator_reaches_a_three_move_goal():
    layout = empty_room()
    start = MiniGridState(layout, (1, 1), 0)  # the north-west corner, facing east
    goal = MiniGridState(layout, (3, 1), 1)  # two cells east, facing south
    d = brute_force_distance(layout, pose(start), pose(goal), 4)
    assert d == 3  # forward, forward, right (by hand; the brute force agrees)
    sim = MiniGridStateEnv()
    planner = ExhaustivePlanner(sim, horizon=3)
    agent = PlannerAgent(planner, simulator_start(sim))
    result = run_episode(sim, sim.start(start), agent, image(goal), lambda td: pose(sim.states(td)[0]) == pose(goal),
                         step_limit=2 * d)
    assert result.success and result.steps == d
    assert torch.equal(result.frames[-1], image(goal))
    assert torch.equal(result.plan_frames[-1], image(goal))  # the first plan already ends on the goal
    assert shortest_path(layout, pose(start), pose(goal)) == [FORWARD, FORWARD, RIGHT]


def test_terminate_on_goal_ends_the_episode_only_on_a_step_onto_the_goal_tile():
    layout = empty_room()
    layout[1, 3] = GOAL  # (x=3, y=1)
    facing = MiniGridState(layout, (2, 1), 0)  # west of the goal, facing it
    on_it = MiniGridState(layout, (3, 1), 1)  # on the goal, facing south
    for terminate in (False, True):
        env = MiniGridStateEnv(terminate_on_goal=terminate)
        check_env_specs(env, seed=0)
        td = env.start([facing] * 4 + [on_it] * 4)
        td["action"] = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 3] * 2), 4)
        out = env.step(td)["next"]
        # by hand: only `forward` from the west cell moves onto the tile; turning or waiting on it does not
        want = [False, False, terminate, False] + [False] * 4
        assert out["terminated"].flatten().tolist() == want and out["done"].flatten().tolist() == want
        assert tuple(out["agent_pos"][2].tolist()) == (3, 1)  # the move itself is MiniGrid's either way


def test_on_done_fail_keeps_plans_off_the_terminal_tile_and_the_episode_stops_there():
    layout = empty_room()
    layout[1, 3] = GOAL
    start = MiniGridState(layout, (2, 1), 0)  # facing the GOAL tile
    # a goal image that the frame on the GOAL tile matches best: VP²'s cost walks onto the tile
    bait = image(MiniGridState(layout, (3, 1), 0))
    sim = MiniGridStateEnv(terminate_on_goal=True)
    picks = {}
    for on_done in ("ignore", "fail"):
        planner = ExhaustivePlanner(sim, goal=bait, horizon=2, on_done=on_done)
        picks[on_done] = int(planner(sim.start(start))["action"].argmax())
        if on_done == "fail":
            # every sequence through the tile pays 3 * 64 * 64 per step from the step onto it
            bound = GoalImageCost().max_frame_cost(bait)
            assert bound == 3 * 64 * 64
            seqs = list(itertools.product(range(4), repeat=2))  # the planner's order (its test above)
            # by hand: onto the tile are forward first, or noop then forward (a turn faces a wall or floor)
            through = torch.tensor([seq[0] == FORWARD or seq == (NOOP, FORWARD) for seq in seqs])
            assert bool((planner.costs[through] >= bound).all()) and bool((planner.costs[~through] < bound).all())
    assert picks == {"ignore": FORWARD, "fail": picks["fail"]} and picks["fail"] != FORWARD
    with pytest.raises(ValueError, match="on_done must be"):
        ExhaustivePlanner(sim, horizon=2, on_done="stop")
    # the real env ends the episode on the tile: a failure, stopped at once
    agent = PlannerAgent(ExhaustivePlanner(sim, horizon=1), simulator_start(sim))
    result = run_episode(sim, sim.start(start), agent, bait, lambda td: False, step_limit=5)
    assert result.ended and not result.success and result.steps == 1 and result.actions == [FORWARD]


# ----------------------------------------------------------------------- the recipe
def _check_outputs(out: Path, episodes: int, agent: str):
    result = json.loads((out / "results.json").read_text())
    assert result["agent"]["agent"] == agent and len(result["episodes"]) == episodes
    for ep in result["episodes"]:
        assert isinstance(ep["success"], bool) and 1 <= ep["steps"] <= ep["step_limit"]
        assert len(ep["decision_seconds"]) >= 1
        assert Path(ep["strip"]).read_bytes()[:8] == PNG
    s = result["summary"]
    assert s["episodes"] == episodes and 0.0 <= s["success_rate"] <= 1.0 and s["seconds_per_decision"] >= 0
    goals = np.load(out / "goals.npz")
    assert goals["goals"].shape == (episodes, 3, 64, 64) and goals["goals"].dtype == np.uint8
    return result


def test_recipe_debug_runs_with_the_simulator(tmp_path):
    out = tmp_path / "sim"
    res = subprocess.run([sys.executable, str(RECIPE), "preset=debug", "checkpoint=simulator", f"out={out}",
                          "train_seeds=300", "progress=false"], capture_output=True, text=True, timeout=600,
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "success" in res.stdout and "s/decision" in res.stdout and "true simulator" in res.stdout
    result = _check_outputs(out, 2, "simulator")
    assert result["config"]["checkpoint"] == "simulator"


def test_recipe_debug_runs_with_a_random_init_checkpoint_and_a_random_policy(tmp_path):
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2)), tmp_path / "ckpt")
    cfg = parse_plan_args(["preset=debug", f"checkpoint={ckpt}", f"out={tmp_path / 'wm'}", "train_seeds=300",
                           "progress=false"])
    result = run_planning(cfg)
    _check_outputs(tmp_path / "wm", 2, "world_model")
    assert result["agent"]["context_frames"] == 1 and result["agent"]["readout"] == "argmax"
    # readout= switches the loaded model's greedy pick; the checkpoint on disk keeps its own
    cfg = parse_plan_args(["preset=debug", f"checkpoint={ckpt}", f"out={tmp_path / 'mean'}", "train_seeds=300",
                           "progress=false", "episodes=1", "readout=mean"])
    assert run_planning(cfg)["agent"]["readout"] == "mean"
    assert json.loads((ckpt / "config.json").read_text())["model"]["transformer"]["readout"] == "argmax"
    cfg = parse_plan_args(["preset=debug", "checkpoint=random", f"out={tmp_path / 'rand'}", "train_seeds=300",
                           "progress=false", "strips=1"])
    result = run_planning(cfg)
    assert result["agent"]["agent"] == "random" and "strip" in result["episodes"][0] and "strip" not in result["episodes"][1]


def test_bad_options_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="unknown task 'nowhere'"):
        parse_plan_args(["task=nowhere"])
    with pytest.raises(FileNotFoundError, match=f"checkpoint={tmp_path / 'missing'}: no such checkpoint folder"):
        parse_plan_args([f"checkpoint={tmp_path / 'missing'}"])
    with pytest.raises(ValueError, match="horizon=0: the planning horizon must be >= 1"):
        parse_plan_args(["horizon=0"])
    with pytest.raises(ValueError, match="planner=mppi"):
        parse_plan_args(["planner=mppi"])
    with pytest.raises(ValueError, match="planner='beam'"):
        parse_plan_args(["planner=beam"])
    with pytest.raises(ValueError, match="unknown option 'horizn'"):
        parse_plan_args(["horizn=3"])
    with pytest.raises(ValueError, match=r"unknown option 'blur'"):
        parse_plan_args(["blur=8"])  # retired (docs/studies: the blurred cost helps the simulator more than a model)
    with pytest.raises(ValueError, match=r"unknown option 'avoid_stays'"):
        parse_plan_args(["avoid_stays=true"])
    with pytest.raises(ValueError, match=r"tile=-8, tile_threshold=0.01: tile >= 0"):
        parse_plan_args(["tile=-8"])
    assert parse_plan_args(["tile=8", "tile_threshold=0.02"]).tile_threshold == 0.02
    with pytest.raises(ValueError, match="readout='median': argmax, mean, or empty"):
        parse_plan_args(["readout=median"])
    with pytest.raises(ValueError, match="tie_tolerance=0.1: only categorical CEM"):
        parse_plan_args(["planner=exhaustive", "tie_tolerance=0.1"])
    # a MetaWorld model cannot plan MiniGrid
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2)), tmp_path / "mw")
    cfg = parse_plan_args(["preset=debug", f"checkpoint={ckpt}", f"out={tmp_path / 'o'}", "train_seeds=50"])
    with pytest.raises(ValueError, match="task=minigrid needs a model trained on Mini-SSMB"):
        run_planning(cfg)


def test_recipe_runs_one_tiny_metaworld_episode(tmp_path):
    pytest.importorskip("metaworld")
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2)), tmp_path / "ckpt")
    cfg = parse_plan_args(["preset=debug", "task=reach", f"checkpoint={ckpt}", "planner=mppi", "episodes=1",
                           f"out={tmp_path / 'mw'}", "progress=false"])
    result = run_planning(cfg)
    ep = result["episodes"][0]
    assert ep["seed"] % 2 == 1 and ep["steps"] <= 3 and isinstance(ep["expert_success"], bool)
    assert ep["expert_first_success"] == -1 or 1 <= ep["expert_first_success"] <= 5  # debug: 5 expert steps
    assert result["agent"]["planner"] == "MPPIGoalPlanner"
    goals = np.load(tmp_path / "mw" / "goals.npz")
    assert goals["seeds"].tolist() == [ep["seed"]] and goals["goals"].shape == (1, 3, 64, 64)
    with pytest.raises(ValueError, match="checkpoint=simulator"):
        parse_plan_args(["task=reach", "checkpoint=simulator"])


def test_goal_error_and_its_summary_by_hand():
    from coco_rl.planning.recipe import goal_error, summarise

    goal = torch.zeros(3, 2, 2, dtype=torch.uint8)
    frame = goal.clone()
    frame[0, 0, 0] = 255  # one channel of one pixel fully off: 1 / 12 of the entries
    assert goal_error(frame, goal) == pytest.approx(1 / 12)
    eps = [{"success": False, "steps": 3, "decision_seconds": [0.1], "goal_error_start": 0.4, "goal_error_final": 0.1},
           {"success": True, "steps": 2, "decision_seconds": [0.2], "goal_error_start": 0.2, "goal_error_final": 0.0},
           {"success": True, "steps": 0, "decision_seconds": [], "goal_error_start": 0.0, "goal_error_final": 0.0}]
    # the third starts on its goal and is left out of the ratio: (0.25 + 0) / 2
    assert summarise(eps)["goal_error_ratio"] == pytest.approx(0.125)
    # MetaWorld records: the expert's first success against the step limit
    for e, first in zip(eps, (50, 30, -1)):
        e.update(expert_first_success=first, step_limit=40)
    summ = summarise(eps)
    assert summ["expert_first_success_mean"] == pytest.approx(40.0) and summ["episodes_limit_below_expert"] == 1


def test_vp2_presets_carry_vp2s_planner_settings():
    # VP²'s settings as its paper and the issue state them: CEM 200 samples x 3 iterations with
    # 10 elites (5%), MPPI 200 samples x 1 iteration; planning horizon 10 for both
    cem = parse_plan_args(["preset=vp2"])
    assert (cem.planner, cem.samples, cem.iterations, cem.elites, cem.horizon) == ("cem", 200, 3, 10, 10)
    mppi = parse_plan_args(["preset=vp2_mppi", "task=reach", "checkpoint=random", "horizon=8"])
    assert (mppi.planner, mppi.samples, mppi.iterations, mppi.horizon) == ("mppi", 200, 1, 8)
    with pytest.raises(ValueError, match="planner=mppi: MPPI plans continuous actions"):
        parse_plan_args(["preset=vp2_mppi"])  # MiniGrid's actions are discrete
    with pytest.raises(ValueError, match=r"unknown preset 'vp3'; presets are \['cpu', 'debug', 'vp2', 'vp2_mppi'\]"):
        parse_plan_args(["preset=vp3"])

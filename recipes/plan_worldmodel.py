"""Closed-loop goal-image planning with a world model (MPC): MiniGrid goal reaching on
held-out rooms, or a MetaWorld task with the scripted expert's final frame as the goal.

    python recipes/plan_worldmodel.py checkpoint=outputs/train_worldmodel/checkpoint      # a trained model
    python recipes/plan_worldmodel.py checkpoint=simulator                 # the true simulator (upper bound)
    python recipes/plan_worldmodel.py checkpoint=random                    # a random policy
    python recipes/plan_worldmodel.py checkpoint=CKPT planner=exhaustive horizon=3
    python recipes/plan_worldmodel.py preset=debug checkpoint=simulator    # seconds: a smoke run
    MUJOCO_GL=egl python recipes/plan_worldmodel.py task=button-press-topdown checkpoint=CKPT planner=mppi episodes=5
    MUJOCO_GL=egl python recipes/plan_worldmodel.py preset=vp2_mppi task=button-press-topdown checkpoint=CKPT device=cuda

Options are ``key=value`` (see ``coco_rl.planning.recipe.PlanConfig``): preset (cpu | debug |
vp2 | vp2_mppi: VP²'s CEM or MPPI settings, for a GPU), checkpoint, task,
planner (cem | exhaustive | mppi | auto), samples, iterations, elites, horizon,
action_repeat, episodes, seed, min_distance, max_distance, step_limit, data, max_steps,
expert_steps, temperature, readout, tile, tile_threshold, tie_tolerance, on_done,
data_seed, train_seeds, strips, threads, out, device, logger (csv | tensorboard | wandb |
mlflow: the summary's scalars, under ``<out>/logs/`` for csv). Writes ``<out>/results.json``, ``<out>/goals.npz`` and
``<out>/strips/episode_NNN.png``; prints the success table.
"""

import sys

from coco_rl.planning.recipe import format_summary, parse_plan_args, run_planning


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return {}
    cfg = parse_plan_args(argv)
    result = run_planning(cfg)
    print()
    print(format_summary(result))
    print(f"results: {cfg.out}/results.json   goals: {cfg.out}/goals.npz   strips: {cfg.out}/strips/   "
          f"({result['seconds']:.0f}s)")
    return result


if __name__ == "__main__":
    main()

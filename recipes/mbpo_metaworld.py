"""DrQ-v2 or MBPO (DrQ-v2 on real + imagined transitions from the world model) on a MetaWorld task.

    python recipes/mbpo_metaworld.py task=button-press-topdown-wall algo=drqv2
    python recipes/mbpo_metaworld.py task=button-press-topdown-wall algo=mbpo world_model=coco
    python recipes/mbpo_metaworld.py algo=mbpo world_model=baseline demos=5      # 5 expert episodes first
    python recipes/mbpo_metaworld.py preset=debug algo=mbpo                      # seconds: a smoke run
    python recipes/mbpo_metaworld.py preset=paper algo=mbpo device=cuda          # the peers' protocol
    python recipes/mbpo_metaworld.py workers=4                                   # 4 env processes
    python recipes/mbpo_metaworld.py workers=16 backend=ray                      # a Ray cluster (the ray extra)
    python recipes/mbpo_metaworld.py resume=true                                 # continue after an interruption

Options are ``key=value`` (``coco_rl.rl.config.RLConfig``, ``DrQV2Config``, ``MBPOConfig``):
task, algo, world_model, preset, total_frames, demos, eval_every, eval_episodes, workers,
backend, seed, device, out, resume, and every agent / world-model field by its name
(hidden_dim, batch_size, lr, n_step, seed_frames, horizon, rollouts, pretrain_updates, ...).
Frame counts include the action repeat. See docs/rl.md.
"""

import sys

from coco_rl.rl.config import parse_overrides
from coco_rl.rl.runner import format_history, run


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return {}
    cfg = parse_overrides(argv)
    result = run(cfg)
    out = cfg.out or cfg.default_out()
    what = cfg.algo + (f" ({cfg.mbpo.world_model} world model)" if cfg.algo == "mbpo" else "")
    fps = result["frames_per_second"]
    print(f"\n{cfg.task}, {what}, seed {cfg.seed}: {result['frames']} frames"
          + (f", {fps:.1f} frames/s this session" if fps else "")
          + (f", demonstrations' success rate {result['demo_success_rate']:.2f}" if result["demo_success_rate"] is not None else ""))
    print(format_history(result["history"]))
    print(f"metrics: {out}/metrics.json, CSV under {out}/logs/, curve {out}/success.png, state {out}/state/")
    return result


if __name__ == "__main__":
    main()

"""DrQ-v2 or MBPO (DrQ-v2 on real + imagined transitions from the world model) on a MetaWorld task.

    python recipes/mbpo_metaworld.py task=button-press-topdown-wall algo=drqv2
    python recipes/mbpo_metaworld.py task=button-press-topdown-wall algo=mbpo mbpo.loss.kind=coco
    python recipes/mbpo_metaworld.py algo=mbpo mbpo.loss.kind=baseline demos=5   # 5 expert episodes first
    python recipes/mbpo_metaworld.py algo=mbpo mbpo.init=outputs/train_worldmodel_metaworld/checkpoint \
        mbpo.model.context_frames=2 mbpo.model.transformer.copy_logit=6 ...      # start from a recipe's model
    python recipes/mbpo_metaworld.py preset=debug algo=mbpo                      # seconds: a smoke run
    python recipes/mbpo_metaworld.py preset=paper algo=mbpo device=cuda          # the peers' protocol
    python recipes/mbpo_metaworld.py workers=4                                   # 4 env processes
    python recipes/mbpo_metaworld.py workers=16 backend=ray                      # a Ray cluster (the ray extra)
    python recipes/mbpo_metaworld.py resume=true                                 # continue after an interruption

Options are dotted ``key=value`` into ``coco_rl.rl.config.RLConfig``: task, algo, preset,
total_frames, demos, eval_every, eval_episodes, workers, backend, seed, device, out, resume,
logger; the agent's ``agent.*`` (``DrQV2Config``: agent.hidden_dim, agent.batch_size, agent.lr,
agent.n_step, agent.seed_frames, ...) and MBPO's ``mbpo.*`` (``MBPOConfig``: mbpo.loss.kind,
mbpo.horizon, mbpo.rollouts, mbpo.pretrain_updates, mbpo.batch, mbpo.lr, mbpo.init, and the
world model ``mbpo.model.*``). Frame counts include the action repeat. See docs/rl.md.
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
    what = cfg.algo + (f" ({cfg.mbpo.loss.kind} world model)" if cfg.algo == "mbpo" else "")
    fps = result["frames_per_second"]
    print(f"\n{cfg.task}, {what}, seed {cfg.seed}: {result['frames']} frames"
          + (f", {fps:.1f} frames/s this session" if fps else "")
          + (f", demonstrations' success rate {result['demo_success_rate']:.2f}" if result["demo_success_rate"] is not None else ""))
    print(format_history(result["history"]))
    print(f"metrics: {out}/metrics.json, CSV under {out}/logs/, curve {out}/success.png, state {out}/state/")
    return result


if __name__ == "__main__":
    main()

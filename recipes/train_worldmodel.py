"""Train a CoCo world model on Mini-SSMB (or a trajectory dataset) and report its controllability.

    python recipes/train_worldmodel.py                          # CoCo, CPU preset, <= 15 min on 2 cores
    python recipes/train_worldmodel.py loss=baseline seed=1     # the plain cross-entropy baseline
    python recipes/train_worldmodel.py preset=debug             # seconds: every code path
    python recipes/train_worldmodel.py preset=full device=cuda  # the paper's 30k/3k states, 50k steps
    python recipes/train_worldmodel.py resume=true              # continue after an interruption
    python recipes/train_worldmodel.py preset=metaworld         # MetaWorld: collects its data, about an hour on 2 cores
    python recipes/train_worldmodel.py data=data/metaworld eval_horizon=4   # any trajectory dataset (continuous actions)
    python recipes/train_worldmodel.py loss=coco init=outputs/base/checkpoint  # fine-tune a pretrained model
    torchrun --nproc_per_node 2 recipes/train_worldmodel.py     # data-parallel

Options are ``key=value`` (see ``coco_rl.training.config.TrainConfig``): loss, size, data,
steps, tokenizer_steps, batch, lr, horizon, lambda_*, seed, device, out, resume, ...
"""

import sys

from coco_rl.training import parse_overrides, run
from coco_rl.training.trainer import describe_objective, format_table


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return {}
    cfg = parse_overrides(argv)
    result = run(cfg)
    if result:
        print(f"\n{result['evaluated_on']}, loss={cfg.loss}, {result['meta']['steps']} steps "
              f"({result['meta']['train_seconds']:.0f}s training, {result['meta']['total_seconds']:.0f}s total)")
        print(describe_objective(cfg))
        print(format_table(result["final"], result["columns"]))
        per = result["final"].get("ARC_per_action")
        if per:
            print("ARC per action: " + ", ".join(f"{name} {value:.4f}" for name, value in per.items())
                  + (f"; tokenizer PSNR (the ceiling) {result['final']['PSNR_tokenizer']:.2f} dB"
                     if "PSNR_tokenizer" in result["final"] else ""))
        print(f"checkpoint: {result['checkpoint']}  (CoCoWorldModelEnv loads it)")
        print(f"metrics:    {cfg.out}/metrics.json, CSV under {cfg.out}/logs/")
        print(f"plots:      {cfg.out}/curves.png, {cfg.out}/predictions.png")
    return result


if __name__ == "__main__":
    main()

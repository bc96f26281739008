"""Train a CoCo world model on Mini-SSMB (or a trajectory dataset) and report its controllability.

    python recipes/train_worldmodel.py                          # CoCo, CPU preset, <= 15 min on 2 cores
    python recipes/train_worldmodel.py loss.kind=baseline seed=1   # the plain cross-entropy baseline
    python recipes/train_worldmodel.py preset=debug             # seconds: every code path
    python recipes/train_worldmodel.py preset=full device=cuda  # the paper's 30k/3k states, 50k steps
    python recipes/train_worldmodel.py resume=true              # continue after an interruption
    python recipes/train_worldmodel.py preset=metaworld         # MetaWorld: collects its data, about an hour on 2 cores
    python recipes/train_worldmodel.py data.name=data/metaworld eval.horizon=4   # any trajectory dataset (continuous actions)
    python recipes/train_worldmodel.py init=outputs/base/checkpoint  # fine-tune a pretrained model
    python recipes/train_worldmodel.py loss.lambda_cyc=1 model.transformer.copy_logit=6 logger=tensorboard
    torchrun --nproc_per_node 2 recipes/train_worldmodel.py     # data-parallel

Options are dotted ``key=value`` into ``coco_rl.training.config.TrainConfig`` (``help=true``
lists them all): steps, horizon, seed, device, out, resume, logger, init, and the groups
``model.*`` (the ``WorldModelConfig``), ``loss.*`` (``kind``, ``lambda_*``, ``cf_fraction``, ...),
``optim.*`` (batch, lr, warmup, weight_decay), ``tokenizer.*`` (steps, batch, lr, init,
decoder_steps, decoder_lr), ``data.*`` (name, dir, algebra, policy) and ``eval.*`` (every,
states, horizon, final_states, grid_states).
"""

import sys

from coco_rl.cli import flatten
from coco_rl.training import parse_overrides, run
from coco_rl.training.trainer import describe_objective, format_table


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help", "help=true") for a in argv):
        print(__doc__)
        print("options (the cpu preset's values):")
        for key, value in flatten(parse_overrides([])).items():
            print(f"  {key}={value}")
        return {}
    cfg = parse_overrides(argv)
    result = run(cfg)
    if result:
        print(f"\n{result['evaluated_on']}, loss={cfg.loss.kind}, {result['meta']['steps']} steps "
              f"({result['meta']['train_seconds']:.0f}s training, {result['meta']['total_seconds']:.0f}s total)")
        print(describe_objective(cfg))
        print(format_table(result["final"], result["columns"]))
        per = result["final"].get("ARC_per_action")
        if per:
            print("ARC per action: " + ", ".join(f"{name} {value:.4f}" for name, value in per.items())
                  + (f"; tokenizer PSNR (the ceiling) {result['final']['PSNR_tokenizer']:.2f} dB"
                     if "PSNR_tokenizer" in result["final"] else ""))
        print(f"checkpoint: {result['checkpoint']}  (CoCoWorldModelEnv loads it)")
        print(f"metrics:    {cfg.out}/metrics.json, {cfg.logger.upper() if cfg.logger == 'csv' else cfg.logger} under {cfg.out}/logs/")
        print(f"plots:      {cfg.out}/curves.png, {cfg.out}/predictions.png")
    return result


if __name__ == "__main__":
    main()

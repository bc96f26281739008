"""Evaluate a world-model checkpoint on a dataset: ARC, DE, PSNR, SSIM, LPIPS and FVD.

    python recipes/eval_worldmodel.py checkpoint=outputs/train_worldmodel/checkpoint data=data/mini_ssmb_small
    python recipes/eval_worldmodel.py checkpoint=CKPT data=data/metaworld horizon=8 samples=4 aggregate=best
    python recipes/eval_worldmodel.py checkpoint=CKPT data='bair/softmotion30_44k/test/*.tfrecords' format=bair
    python recipes/eval_worldmodel.py checkpoint=CKPT data=robonet/hdf5 format=robonet lpips=vgg fvd=true
    MUJOCO_GL=egl python recipes/eval_worldmodel.py checkpoint=CKPT data=data/metaworld simulator_branches=true max_clips=96

Mini-SSMB folders give the branch form of ARC; trajectory datasets and raw files the delta
form (docs/metrics.md). LPIPS and FVD run when their weight files are present
(``lpips=auto``, ``fvd=auto``); the printed notes say why one was skipped. On a MetaWorld
collection ``simulator_branches=true`` gives the branch form instead: each test clip is
replayed and branched in the simulator under the factual, the inverse and the zero actions
(cached in ``branches_cache=``, default ``<out>/branches_<horizon>_<clips>.safetensors``),
and the table also gives the true simulator's own scores; ``tasks=a,b`` keeps those tasks'
clips (a model trained on one task, e.g. an MBPO run's ``world_model/``). Options are
``key=value`` (see ``coco_rl.evaluation.recipe.EvalConfig``). Writes
``<out>/metrics.json`` and ``<out>/rollouts.png``, and the metrics to ``logger=`` (csv, the
default, under ``<out>/logs/``; tensorboard, wandb or mlflow).
"""

import sys

from coco_rl.evaluation.recipe import evaluate_checkpoint, parse_eval_args


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return {}
    cfg = parse_eval_args(argv)
    result = evaluate_checkpoint(cfg)
    m = result["metrics"]
    cols = result["columns"]
    print(f"\n{result['dataset']} ({result['split']}), {m['form']} form"
          + (f", {m['n_clips']} clips of {m['horizon']} steps, {m['samples']} sample(s) per clip ({m['aggregate']})" if m["form"] == "delta" else ""))
    if m["form"] == "simulator_branches":
        sim = m["simulator"]
        print(f"{m['n_clips']} clips of {m['horizon']} steps; replay check: max |diff| {m['replay_max_abs_diff']}; "
              f"true simulator: delta ARC_ref {sim['delta']['ARC_ref']:.4f}, ARC_inv {sim['delta']['ARC_inv']:.4f}, "
              f"DE {sim['delta']['DE']:.4f}; branch ARC {sim['branch']['ARC_branch']:.4f} (chance 1/3)")
    widths = [max(13, len(c) + 1) for c in cols]
    print("".join(f"{c:>{w}}" for c, w in zip(cols, widths)))
    print("".join(f"{m[c]:>{w}.4f}" for c, w in zip(cols, widths)))
    for note in result["notes"]:
        print(f"note: {note}")
    print(f"metrics: {cfg.out}/metrics.json   grid: {result['grid']}   ({result['seconds']:.0f}s)")
    return result


if __name__ == "__main__":
    main()

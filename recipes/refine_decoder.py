"""Refine a finished world model's decoder on its frozen codes (``coco_rl.training.decoder``).

    python recipes/refine_decoder.py --checkpoint outputs/train_worldmodel/checkpoint \\
        --data data/metaworld_explore50 --steps 3000 --out outputs/refined/checkpoint
    python recipes/refine_decoder.py --checkpoint OTHER_MODEL --decoder-from outputs/refined/checkpoint --out ...

The codes, so the transformer, stay as they were; the frames sharpen. ``--decoder-from`` hands
one refined decoder to another model of the same tokenizer (its encoder must be equal), so a
paired study refines once. On a trajectory dataset with a test split it prints the tokenizer's
delta-form ceiling after the refinement. The checkpoint is written to ``--out`` atomically.
"""

import argparse
from pathlib import Path

import torch

from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.evaluation.delta import tokenizer_ceiling
from coco_rl.loggers import LOGGERS, log_scalars, make_logger
from coco_rl.models.checkpoint import load_checkpoint, save_checkpoint
from coco_rl.training.decoder import refine_decoder, transplant_decoder
from coco_rl.training.trainer import tokenizer_frames


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="world-model checkpoint folder")
    parser.add_argument("--out", required=True, help="where the refined checkpoint is written")
    parser.add_argument("--data", default=None, help="trajectory dataset whose train frames it trains on")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--decoder-from", default=None,
                        help="take the decoder of this checkpoint (same encoder) instead of training one")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--logger", choices=LOGGERS, default="csv",
                        help="where the refinement's scalars also go (TorchRL's loggers; beside --out, in <out>_logs/)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint, device=args.device)
    info: dict = {"from": args.checkpoint}
    if args.decoder_from:
        transplant_decoder(model.tokenizer, load_checkpoint(args.decoder_from, device=args.device).tokenizer)
        info["decoder_from"] = args.decoder_from
    else:
        if args.data is None:
            raise SystemExit("--data is needed to train the decoder (or pass --decoder-from)")
        train = TrajectoryDataset(args.data, "train")
        info.update(refine_decoder(model.tokenizer, tokenizer_frames(train.data), args.steps, lr=args.lr,
                                   batch=args.batch, seed=args.seed, progress=not args.quiet))
        info["data"] = args.data
        test = TrajectoryDataset(args.data, "test") if "test" in train.metadata.get("splits", {}) else None
        if test is not None and len(test.clips(4)):
            info["ceiling"] = tokenizer_ceiling(model.tokenizer, test, horizon=4)
            print(f"tokenizer on {args.data}/test: {info['ceiling']}")
    out = save_checkpoint(model, args.out, training={"phase": "decoder refinement", **info})
    log_scalars(make_logger(args.logger, Path(args.out).parent, name=f"{Path(args.out).name}_logs"), "decoder",
                {**info, **info.get("ceiling", {})})
    print(f"refined checkpoint: {out}")
    return out


if __name__ == "__main__":
    main()

"""How much of a world-model update each loss term asks for (issue 11, target 4): the norm
of each term's gradient on the transformer's parameters, for a freshly initialised model on
a batch of real clips, beside the step's clip norm (1.0 in the trainer and in MBPO).

    python experiments/head_gradients.py --data data/metaworld_explore \\
        --tokenizer outputs/paired_metaworld_local/tokenizer --set copy_logit=6

On MetaWorld's raw rewards (up to 40 a step at action repeat 4) the reward MSE's gradient
was ~60x the token cross-entropy's: after clipping, the dynamics got a few percent of each
update. Terms: ``loss_ref`` (cross-entropy), ``loss_reward`` on the raw reward and on
``symlog`` of it (MBPO's target), ``loss_pix`` per unit of ``lambda_pix``. With
``--set detach_heads=true`` the reward's gradient on the trunk is 0 and only its head's remains
(it still enters the step's clip norm; AdamW's per-parameter normalisation makes a common
scale of the cross-entropy's gradients nearly irrelevant, their direction is what the
reward's gradient had taken).
"""

from __future__ import annotations

import argparse

import torch

from coco_rl.cli import set_options
from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.models import CoCoWorldModel, WorldModelConfig, load_checkpoint
from coco_rl.objectives import PredictionLoss
from coco_rl.rl.mbpo import symlog


def gradient_norms(model: CoCoWorldModel, batch) -> dict[str, float]:
    """``{term: ||d term / d transformer||}`` on ``batch``, and the reward's and the trunk's split."""
    params = [p for p in model.transformer.parameters() if p.requires_grad]
    trunk = {id(p) for n, p in model.transformer.named_parameters() if n.startswith("blocks.")}
    loss = PredictionLoss(model, horizon=1, lambda_pix=1.0)
    sym = batch.clone()
    sym.set(("next", "reward"), symlog(sym.get(("next", "reward"))))
    out, out_sym = loss(batch), loss(sym)
    terms = {"loss_ref": out["loss_ref"], "loss_reward": out["loss_reward"],
             "loss_reward_symlog": out_sym["loss_reward"], "loss_pix per unit": out["loss_pix"]}
    norms = {}
    for name, value in terms.items():
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        sq = [(g.double() ** 2).sum() for g in grads if g is not None]
        on_trunk = [(g.double() ** 2).sum() for p, g in zip(params, grads) if g is not None and id(p) in trunk]
        norms[name] = float(torch.stack(sq).sum().sqrt()) if sq else 0.0
        norms[f"{name} (blocks only)"] = float(torch.stack(on_trunk).sum().sqrt()) if on_trunk else 0.0
        norms[f"{name} value"] = float(value.detach())
    return norms


def main(argv=None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--tokenizer", required=True, help="a trained tokenizer (or world-model) checkpoint")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="WorldModelConfig.preset options: copy_logit, detach_heads, reward_head")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    tok = load_checkpoint(args.tokenizer)
    kinds = {"copy_logit": float, "detach_heads": lambda v: v.lower() == "true", "reward_head": str}
    kw = {}
    for pair in args.set:
        key, _, value = pair.partition("=")
        if key not in kinds:
            raise SystemExit(f"--set {pair!r}: options are {sorted(kinds)}")
        kw[key] = kinds[key](value)
    t = tok.config.tokenizer
    cfg = set_options(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1),
                      {"tokenizer.encoder_norm": t.encoder_norm, "tokenizer.encoder_kernel": t.encoder_kernel,
                       "tokenizer.grid": t.grid, **{f"transformer.{k}": v for k, v in kw.items()}})
    model = CoCoWorldModel(cfg)
    model.tokenizer.load_state_dict(tok.tokenizer.state_dict())
    batch = TrajectoryDataset(args.data, "train").replay_buffer(args.batch, 2).sample()
    norms = gradient_norms(model, batch)
    for name in ("loss_ref", "loss_reward", "loss_reward_symlog", "loss_pix per unit"):
        print(f"{name:>20}: value {norms[name + ' value']:9.4f}  gradient {norms[name]:9.3f}  "
              f"on the blocks {norms[name + ' (blocks only)']:9.3f}  ({norms[name] / norms['loss_ref']:.1f}x the cross-entropy's)")
    return norms


if __name__ == "__main__":
    main()

"""Can a reward head read the reward off a world model's (frozen) states? Fits heads on the
states of ``--train`` random training transitions (teacher-forced, one step) and scores them
on ``--test`` test transitions: a linear map and a one-hidden-layer MLP, each on the mean of
the frame's slot states (what the default ``reward_head="linear"`` reads) and on every slot's
state (what ``reward_head="slots"`` reads).

    python experiments/reward_probe.py --data data/metaworld_explore \\
        --checkpoint outputs/paired_metaworld_local/metaworld_local_pix/seed0/baseline__detached_heads/checkpoint
"""

from __future__ import annotations

import argparse

import torch
import torch.nn as nn

from coco_rl.data.trajectories import TrajectoryDataset
from coco_rl.models import load_checkpoint


@torch.no_grad()
def states(model, dataset, n: int, generator: torch.Generator, batch: int = 256):
    """``(slot states [n, N, D], rewards [n, 1])`` of ``n`` random transitions."""
    idx = torch.randperm(len(dataset.data), generator=generator)[:n]
    hs, rs = [], []
    for lo in range(0, len(idx), batch):
        td = dataset.data[idx[lo : lo + batch]]
        cur, nxt = model.encode(td["pixels"]), model.encode(td["next", "pixels"])
        hs.append(model.predict(cur[:, None], td["action"].float()[:, None], nxt[:, None])["hidden"][:, 0])
        rs.append(td["next", "reward"].float())
    return torch.cat(hs), torch.cat(rs)


def fit(head: nn.Module, x: torch.Tensor, y: torch.Tensor, steps: int, seed: int) -> nn.Module:
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(head.parameters(), 1e-3)
    for _ in range(steps):
        i = torch.randint(0, len(x), (64,), generator=g)
        loss = ((head(x[i]) - y[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return head


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--train", type=int, default=4000)
    parser.add_argument("--test", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    model = load_checkpoint(args.checkpoint).eval()
    g = torch.Generator().manual_seed(args.seed)
    htr, rtr = states(model, TrajectoryDataset(args.data, "train"), args.train, g)
    hte, rte = states(model, TrajectoryDataset(args.data, "test"), args.test, g)
    out = {"test_variance": float(rte.var(unbiased=False))}
    print(f"test reward variance (the MSE of predicting the mean): {out['test_variance']:.2f}")
    for name, pool in (("mean of the slots", lambda h: h.mean(1)), ("every slot", lambda h: h.flatten(1))):
        xtr, xte = pool(htr), pool(hte)
        d = xtr.shape[1]
        for kind in ("linear", "mlp"):
            torch.manual_seed(args.seed)
            head = nn.Linear(d, 1) if kind == "linear" else nn.Sequential(nn.Linear(d, 256), nn.GELU(), nn.Linear(256, 1))
            head = fit(head, xtr, rtr, args.steps, args.seed)
            with torch.no_grad():
                mse = {"train": float(((head(xtr) - rtr) ** 2).mean()), "test": float(((head(xte) - rte) ** 2).mean())}
            out[f"{kind} on {name}"] = mse
            print(f"{kind:>6} on {name:<17}: train MSE {mse['train']:8.2f}  test MSE {mse['test']:8.2f}")
    return out


if __name__ == "__main__":
    main()

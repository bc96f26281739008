"""Does a world model's one-step prediction use the action? Teacher-forced token
cross-entropy on real transitions of a trajectory dataset under the true actions, the
actions shuffled across the batch (another transition's action: the marginal) and the
inverse actions, on every token and on the tokens that change (``z_{t+1} != z_t``).

A model that ignores the action scores the three alike; one that uses it is worst under the
inverse. It needs no counterfactual ground truth, so it reads any collection (MetaWorld,
BAIR), and it separates "the model cannot predict the change" (high cross-entropy on
changed tokens under the true actions) from "it predicts the change without the action"
(low, and the same under the shuffled ones). Also the reward head's MSE under the true
actions, beside the reward's variance (the MSE of predicting the mean).

Examples:
    >>> import tempfile, torch
    >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories, TrajectoryDataset
    >>> from coco_rl.evaluation.action_use import action_sensitivity
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> g = torch.Generator().manual_seed(0)
    >>> traj = make_trajectory(torch.randint(0, 255, (9, 3, 64, 64), dtype=torch.uint8, generator=g),
    ...                        torch.rand(8, 4, generator=g) * 2 - 1)
    >>> root = write_trajectories(tempfile.mkdtemp() + "/d", {"test": [traj]}, source="toy")
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=1))
    >>> out = action_sensitivity(model, TrajectoryDataset(root, "test"), max_transitions=6)
    >>> sorted(out["ce"]), out["transitions"]
    (['inverse', 'shuffled', 'true'], 6)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..models.world_model import CoCoWorldModel

__all__ = ["action_sensitivity"]


@torch.no_grad()
def action_sensitivity(model: CoCoWorldModel, dataset, max_transitions: int = 256, seed: int = 0,
                       batch: int = 128) -> dict:
    """The scores above on ``max_transitions`` transitions of ``dataset`` drawn at random
    (``seed``; 0: all). A model with ``C`` context frames sees the ``C`` frames ending in
    ``s_t``; only transitions with ``C - 1`` frames of their episode before them are drawn.
    Returns ``{"ce": {name: {"all", "changed"}}, "changed_share", "reward_mse",
    "reward_var", "transitions"}``; cross-entropies in nats per token."""
    c = model.config.context_frames
    model.eval()
    g = torch.Generator().manual_seed(seed)
    eligible = torch.nonzero(dataset.data["step"] >= c - 1).squeeze(-1)
    if len(eligible) == 0:
        raise ValueError(f"no transition of {dataset.root}/{dataset.split} has the {c} context frames the model needs")
    idx = eligible[torch.randperm(len(eligible), generator=g)[: max_transitions or len(eligible)]]
    # one permutation for the whole set, without fixed points: every transition gets another's action
    shift = torch.roll(torch.arange(len(idx)), 1)
    actions = dataset.data[idx]["action"].float()
    variants = {"true": actions, "shuffled": actions[shift], "inverse": model.algebra.inverse_action(actions)[0]}
    sums = {name: torch.zeros(2, dtype=torch.float64) for name in variants}
    changed = total = 0
    sq_err = torch.zeros((), dtype=torch.float64)
    rewards = []
    for lo in range(0, len(idx), batch):
        td = dataset.data[idx[lo : lo + batch]]
        ctx = model.encode(dataset.context(idx[lo : lo + batch], c))  # (b, C, N)
        cur, nxt = ctx[:, -1], model.encode(td["next", "pixels"])  # (b, N)
        moved = cur != nxt
        changed, total = changed + int(moved.sum()), total + moved.numel()
        reward = td["next", "reward"].float().to(model.device)  # (b, 1)
        rewards.append(reward)
        for name, act in variants.items():
            out = model.predict(ctx, act[lo : lo + batch, None].to(model.device), nxt[:, None])
            ce = F.cross_entropy(out["logits"][:, 0].flatten(0, 1).float(), nxt.flatten(), reduction="none")
            ce = ce.view(nxt.shape).double()
            sums[name] += torch.stack([ce.sum(), ce[moved].sum()]).cpu()
            if name == "true":
                sq_err += ((out["reward"][:, 0].double() - reward.double()) ** 2).sum().cpu()
    rewards = torch.cat(rewards).double()
    return {
        "ce": {name: {"all": float(s[0]) / total, "changed": float(s[1]) / max(changed, 1)} for name, s in sums.items()},
        "changed_share": changed / total,
        "reward_mse": float(sq_err) / len(idx),
        "reward_var": float(rewards.var(unbiased=False)),
        "transitions": len(idx),
    }

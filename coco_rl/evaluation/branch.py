"""Branch evaluation on Mini-SSMB: the true next frame of every action is known, so
controllability is measured in branch form (``docs/metrics.md``), frame quality on the
prediction under the factual action, and whether each predicted frame keeps the agent
(:mod:`coco_rl.metrics.agent`). The tokenizer's reconstruction of the true frames is the
ceiling of every figure (``PSNR_tokenizer``, ``agent_kept_tokenizer``, ``tokenizer_ceiling``).

Examples:
    >>> import tempfile
    >>> from coco_rl.data import MiniSSMB, make_mini_ssmb
    >>> from coco_rl.evaluation import branch
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=20, n_test=16, progress=False)
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2))
    >>> table = branch.evaluate(model, MiniSSMB(root, "test"), progress=False)
    >>> all(k in table for k in (*branch.COLUMNS, "PSNR_tokenizer", "agent_kept_tokenizer"))
    True
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase

from ..frames import to_uint8
from ..metrics.controllability import evaluate_controllability
from ..metrics.video import psnr, ssim
from ..models.world_model import CoCoWorldModel
from ..viz import save_frame_grid
from .common import spread_indices
from .references import TokenizerCeiling

__all__ = ["COLUMNS", "CEILING_KEYS", "WorldModelPredictor", "evaluate", "grid_indices", "prediction_quality",
           "save_grid", "tokenizer_ceiling"]

COLUMNS = ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "ARC_forward_free", "ARC_forward_blocked",
           "agent_kept_min", "DE", "DE_mse", "PSNR", "SSIM")

CEILING_KEYS = ("ARC_ref", "ARC_inv", "ARC_forward_free", "ARC_forward_blocked", "agent_kept_min",
                "agent_kept_per_action")
"""The figures of :func:`tokenizer_ceiling` kept in the table's ``tokenizer_ceiling`` entry."""


class WorldModelPredictor:
    """The ``predict(context, actions)`` protocol of
    :func:`~coco_rl.metrics.evaluate_controllability` for a world model (greedy)."""

    def __init__(self, model: CoCoWorldModel):
        self.model = model

    @torch.no_grad()
    def __call__(self, context: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        frames = context["context", "pixels"]  # (n, C, 3, H, W)
        return self.model.imagine(self.model.encode(frames), actions.to(self.model.device))["pixels"].cpu()


@torch.no_grad()
def prediction_quality(model: CoCoWorldModel, dataset, indices: torch.Tensor, batch_size: int = 256) -> dict:
    """PSNR / SSIM of the next frame predicted under the factual action, and of the
    tokenizer's own reconstruction of that frame (the ceiling)."""
    c = model.config.context_frames
    scores = {"PSNR": [], "SSIM": [], "PSNR_tokenizer": []}
    for chunk in torch.as_tensor(indices).split(batch_size):
        batch = dataset.branch_batch(chunk, c)
        pred = model.imagine(model.encode(batch["context", "pixels"]), batch["action"][:, None].to(model.device))["pixels"][:, 0].cpu()
        truth = batch["next", "pixels"]
        recon = to_uint8(model.decode(model.encode(truth))).cpu()
        scores["PSNR"].append(psnr(pred, truth))
        scores["SSIM"].append(ssim(pred, truth))
        scores["PSNR_tokenizer"].append(psnr(recon, truth))
    return {k: float(torch.cat(v).mean()) for k, v in scores.items()}


@torch.no_grad()
def tokenizer_ceiling(model: CoCoWorldModel, dataset, indices: torch.Tensor, batch_size: int = 256) -> dict:
    """The controllability table (:data:`CEILING_KEYS`) of the tokenizer's reconstruction of
    the true next frame under each action: what a transformer that chose every token right
    would score with this tokenizer."""
    table = evaluate_controllability(TokenizerCeiling(model), dataset, context_frames=model.config.context_frames,
                                     batch_size=batch_size, indices=indices, progress=False)
    return {k: table[k] for k in CEILING_KEYS}


def evaluate(
    model: CoCoWorldModel, dataset, indices: Sequence[int] | torch.Tensor | None = None, *,
    batch_size: int = 256, progress: bool = True, ceiling: bool = True,
) -> dict:
    """Controllability (ARC, DE, the forward split, agent kept) on the branches, PSNR / SSIM
    of the factual prediction, and the tokenizer's ceilings: ``PSNR_tokenizer`` and, with
    ``ceiling``, ``agent_kept_tokenizer`` (the ceiling of ``agent_kept_min``) and
    ``tokenizer_ceiling`` (:func:`tokenizer_ceiling`). A training curve's points skip those
    two: the tokenizer is frozen while the world model trains, so they are the final
    evaluation's."""
    was_training = model.training
    model.eval()
    if indices is None:
        indices = torch.arange(len(dataset))
    table = evaluate_controllability(
        WorldModelPredictor(model), dataset, context_frames=model.config.context_frames,
        batch_size=batch_size, indices=indices, progress=progress,
    )
    table.update(prediction_quality(model, dataset, torch.as_tensor(indices), batch_size))
    if ceiling:
        ceil = tokenizer_ceiling(model, dataset, torch.as_tensor(indices), batch_size)
        table.update(agent_kept_tokenizer=ceil["agent_kept_min"], tokenizer_ceiling=ceil)
    model.train(was_training)
    return table


def grid_indices(dataset, rows: int, pool: Sequence[int] | torch.Tensor | None = None) -> torch.Tensor:
    """The states a grid of ``rows`` rows shows, in index order: ``rows // 2`` states whose
    forward move is blocked (the split's ``blocked`` entry), spread evenly over the blocked
    states of ``pool`` (default: the whole split), and the other rows spread evenly over its
    free states; when one kind runs short the other fills its rows.

    Examples:
        >>> import tempfile
        >>> from coco_rl.data import MiniSSMB, make_mini_ssmb
        >>> test = MiniSSMB(make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=20, n_test=40, progress=False), "test")
        >>> idx = grid_indices(test, 6)
        >>> len(idx), int(test.data["blocked"][idx].sum())
        (6, 3)
    """
    pool = torch.arange(len(dataset)) if pool is None else torch.as_tensor(pool, dtype=torch.long)
    blocked = dataset.data["blocked"][pool].to(torch.bool)
    kinds = [pool[blocked], pool[~blocked]]
    n_blocked = min(rows // 2, len(kinds[0]))
    n_free = min(rows - n_blocked, len(kinds[1]))
    n_blocked = min(rows - n_free, len(kinds[0]))
    # spread_indices(n, 0) means every index: a kind with no rows contributes none
    picks = [states[spread_indices(len(states), k)] for states, k in zip(kinds, (n_blocked, n_free)) if k > 0]
    return torch.cat(picks).sort().values if picks else pool[:0]


@torch.no_grad()
def save_grid(model: CoCoWorldModel, dataset, indices: Sequence[int], path: str | os.PathLike) -> Path:
    """Rows: test states (``indices``; the trainer and the eval recipe pick them with
    :func:`grid_indices`: half of them blocked forward moves), each labelled with its index
    and whether its forward move is blocked or free. Columns: ``s_t``, then the true and the
    predicted next frame for every action."""
    was_training = model.training
    model.eval()
    alg = dataset.algebra
    batch = dataset.branch_batch(torch.as_tensor(indices), model.config.context_frames)
    n = batch.batch_size[0]
    ctx = model.encode(batch["context", "pixels"])
    columns, labels = [batch["pixels"]], ["s_t"]
    for a, name in enumerate(alg.names):
        onehot = torch.zeros(n, 1, alg.n, dtype=torch.long)
        onehot[..., a] = 1
        pred = model.imagine(ctx, onehot.to(model.device))["pixels"][:, 0].cpu()
        columns += [batch["branches", "pixels"][:, a], pred]
        labels += [f"true {name}", f"pred {name}"]
    model.train(was_training)
    blocked = batch["blocked"].tolist()
    rows = [f"{int(i)} {'blocked' if b else 'free'}" for i, b in zip(torch.as_tensor(indices).tolist(), blocked)]
    title = (f"next frame under each action: truth vs model ({sum(blocked)} of {n} rows: "
             "forward blocked by a wall or ball)")
    return save_frame_grid(torch.stack(columns, 1), path, row_labels=rows, col_labels=labels, title=title)

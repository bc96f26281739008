"""Branch evaluation on Mini-SSMB: the true next frame of every action is known, so
controllability is measured in branch form (``docs/metrics.md``), and frame quality on the
prediction under the factual action.

Examples:
    >>> import tempfile
    >>> from coco_rl.data import MiniSSMB, make_mini_ssmb
    >>> from coco_rl.evaluation import branch
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=20, n_test=16, progress=False)
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2))
    >>> table = branch.evaluate(model, MiniSSMB(root, "test"), progress=False)
    >>> [k in table for k in (*branch.COLUMNS, "PSNR_tokenizer")]
    [True, True, True, True, True, True, True, True, True]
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

__all__ = ["COLUMNS", "WorldModelPredictor", "evaluate", "prediction_quality", "save_grid"]

COLUMNS = ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "DE", "DE_mse", "PSNR", "SSIM")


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


def evaluate(
    model: CoCoWorldModel, dataset, indices: Sequence[int] | torch.Tensor | None = None, *,
    batch_size: int = 256, progress: bool = True,
) -> dict:
    """Controllability (ARC, DE) on the branches plus PSNR / SSIM of the factual prediction."""
    was_training = model.training
    model.eval()
    if indices is None:
        indices = torch.arange(len(dataset))
    table = evaluate_controllability(
        WorldModelPredictor(model), dataset, context_frames=model.config.context_frames,
        batch_size=batch_size, indices=indices, progress=progress,
    )
    table.update(prediction_quality(model, dataset, torch.as_tensor(indices), batch_size))
    model.train(was_training)
    return table


@torch.no_grad()
def save_grid(model: CoCoWorldModel, dataset, indices: Sequence[int], path: str | os.PathLike) -> Path:
    """Rows: test states. Columns: ``s_t``, then true and predicted next frame for every action."""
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
    return save_frame_grid(torch.stack(columns, 1), path, col_labels=labels, title="next frame under each action: truth vs model")

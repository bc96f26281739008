"""Evaluating a world model on trajectory datasets (MetaWorld, BAIR, RoboNet, VP2): only
the factual future is known, so controllability is measured in delta form
(``docs/metrics.md``) and quality on open-loop rollouts of the factual actions.

For each clip (``C`` context frames ending in ``s_t``, the next ``K`` actions and true
frames) the model rolls out greedily under the reference actions, their inverse sequence
and the zero action: these give ARC (delta form) and DE. Video quality (PSNR, SSIM and,
when given, LPIPS) is measured on the reference rollout; with ``samples = N > 1`` the
model also draws ``N`` sampled rollouts (temperature ``temperature``) and every per-video
score is aggregated over them (``aggregate="best"``: best of N as iVideoGPT reports;
``"mean"``: the expectation). FVD compares the set of true clips with the set of first
samples. ``PSNR_tokenizer`` is the PSNR of the tokenizer's own reconstruction of the true
future: the ceiling of the rollout's scores (and, since DE compares decoded frames with
``s_t``, reconstruction error also shows up as drift).

Examples:
    >>> import tempfile, torch
    >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories, TrajectoryDataset
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> from coco_rl.training.rollout_eval import evaluate_trajectories
    >>> g = torch.Generator().manual_seed(0)
    >>> traj = make_trajectory(torch.randint(0, 255, (9, 3, 64, 64), dtype=torch.uint8, generator=g),
    ...                        torch.rand(8, 4, generator=g) * 2 - 1)
    >>> root = write_trajectories(tempfile.mkdtemp() + "/d", {"test": [traj]}, source="toy")
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2))
    >>> table = evaluate_trajectories(model, TrajectoryDataset(root, "test"), horizon=2, progress=False)
    >>> table["n_clips"], table["aggregate"], sorted(k for k in table if k.isupper() or k[:3] in ("ARC", "PSN"))[:3]
    (4, 'greedy', ['ARC_inv', 'ARC_ref', 'DE'])
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch
from tqdm.auto import tqdm

from ..actions import inverse_sequence
from ..metrics.controllability import (
    add_sums,
    arc_delta_from_sums,
    arc_delta_sums,
    drift_energy_from_sums,
    drift_energy_sums,
)
from ..metrics.video import aggregate_samples, psnr, ssim
from ..models.tokenizer import VideoTokenizer
from ..models.world_model import CoCoWorldModel
from ..viz import save_frame_grid
from .evaluation import spread_indices

__all__ = ["rollout", "evaluate_trajectories", "clip_batch", "save_rollout_grid", "TRAJECTORY_COLUMNS"]

TRAJECTORY_COLUMNS = ("ARC_ref", "ARC_inv", "DE", "DE_mse", "PSNR", "SSIM")


@torch.no_grad()
def rollout(model: CoCoWorldModel, context: torch.Tensor, actions: torch.Tensor, *, temperature: float = 0.0,
            generator: torch.Generator | None = None) -> torch.Tensor:
    """Open-loop tokens ``[B, K, N]`` from context tokens ``[B, C, N]`` and actions ``[B, K, A]``.

    Longer horizons than the model's ``max_frames`` allow slide the ``C``-frame window one
    frame at a time, as :class:`~coco_rl.envs.CoCoWorldModelEnv` does.
    """
    c, k = context.shape[1], actions.shape[1]
    if c + k <= model.config.transformer.max_frames:
        return model.imagine(context, actions, temperature=temperature, generator=generator, decode=False)["tokens"]
    window, out = context, []
    for i in range(k):
        nxt = model.imagine(window, actions[:, i : i + 1], temperature=temperature, generator=generator, decode=False)["tokens"]
        out.append(nxt)
        window = torch.cat([window, nxt], 1)[:, -c:]
    return torch.cat(out, 1)


def clip_batch(dataset, clips: torch.Tensor, context_frames: int) -> dict[str, torch.Tensor]:
    """Context frames, ``s_t``, actions and true future of clips given as ``[n, C - 1 + K]``
    storage indices (from :meth:`~coco_rl.data.TrajectoryDataset.clips`)."""
    data = dataset.data
    c = context_frames
    flat = clips.reshape(-1)
    pixels = data["pixels"][flat].reshape(*clips.shape, *data["pixels"].shape[1:])  # (n, C-1+K, 3, H, W)
    return {
        "context": pixels[:, :c],  # (n, C, 3, H, W)
        "current": pixels[:, c - 1],  # (n, 3, H, W)
        "actions": data["action"][clips[:, c - 1 :]],  # (n, K, A)
        "future": data["next", "pixels"][clips[:, c - 1 :].reshape(-1)].reshape(clips.shape[0], -1, *pixels.shape[2:]),
    }


def _video_scores(pred: torch.Tensor, truth: torch.Tensor, lpips_fn) -> dict[str, torch.Tensor]:
    """Per-video scores ``[n]`` of uint8 rollouts ``[n, K, 3, H, W]`` (means over frames)."""
    n, k = truth.shape[:2]
    p, t = pred.flatten(0, 1), truth.flatten(0, 1)
    out = {"PSNR": psnr(p, t).view(n, k).mean(1), "SSIM": ssim(p, t).view(n, k).mean(1)}
    if lpips_fn is not None:
        out["LPIPS"] = lpips_fn(p, t).view(n, k).mean(1).cpu()
    return out


_HIGHER_IS_BETTER = {"PSNR": True, "SSIM": True, "LPIPS": False}


@torch.no_grad()
def evaluate_trajectories(
    model: CoCoWorldModel,
    dataset,
    *,
    horizon: int = 1,
    clips: torch.Tensor | None = None,
    max_clips: int | None = None,
    samples: int = 1,
    aggregate: str = "best",
    temperature: float = 1.0,
    lpips: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    fvd: Callable[[torch.Tensor, torch.Tensor], float] | None = None,
    batch_size: int = 64,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """ARC (delta form), DE, PSNR, SSIM (+ LPIPS, FVD when given) over a trajectory split.

    Args:
        model: the world model (its ``algebra`` gives the zero and inverse actions).
        dataset: a :class:`~coco_rl.data.TrajectoryDataset` split.
        horizon: ``K``, steps rolled out per clip.
        clips: ``[n, C - 1 + K]`` storage indices; default: every non-overlapping window.
        max_clips: keep this many clips, evenly spread (``None``: all).
        samples: ``N`` sampled rollouts per clip for the video scores (1: the greedy one).
        aggregate: ``"best"`` (best of N per video) or ``"mean"`` over the N samples.
        temperature: sampling temperature when ``samples > 1``.
        lpips: ``lpips(pred, truth) -> [n]`` on uint8 frames, e.g. :class:`~coco_rl.metrics.lpips.LPIPS`.
        fvd: ``fvd(real, fake) -> float`` on uint8 videos ``[n, T, 3, H, W]``.
    """
    if aggregate not in ("best", "mean"):
        raise ValueError(f"aggregate must be 'best' or 'mean', got {aggregate!r}")
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    c = model.config.context_frames
    if clips is None:
        clips = dataset.clips(c - 1 + horizon)
    if clips.ndim != 2 or clips.shape[1] != c - 1 + horizon:
        raise ValueError(f"clips must be [n, {c - 1 + horizon}] (context {c}, horizon {horizon}), got {tuple(clips.shape)}")
    if max_clips is not None:
        clips = clips[spread_indices(len(clips), max_clips)]
    was_training = model.training
    model.eval()
    alg = model.algebra
    gen = torch.Generator(device=model.device).manual_seed(seed)
    arc_acc: dict = {}
    de_acc: dict = {}
    scores: dict[str, list[torch.Tensor]] = {}
    real_videos, fake_videos = [], []
    to_px = lambda tok: VideoTokenizer.to_uint8(model.decode(tok)).cpu()  # noqa: E731
    for chunk in tqdm(clips.split(batch_size), desc="rollouts", disable=not progress):
        b = clip_batch(dataset, chunk, c)
        ctx = model.encode(b["context"])
        act = b["actions"].to(model.device)
        inv, _ = inverse_sequence(act, alg)
        pred_ref = to_px(rollout(model, ctx, act))
        pred_inv = to_px(rollout(model, ctx, inv))
        pred_zero = to_px(rollout(model, ctx, alg.zero_action(act)))
        add_sums(arc_acc, arc_delta_sums(b["current"], b["future"], pred_ref, pred_inv))
        add_sums(de_acc, drift_energy_sums(b["current"], pred_zero, b["future"]))
        if samples == 1:
            sampled = [pred_ref]
        else:
            sampled = [to_px(rollout(model, ctx, act, temperature=temperature, generator=gen)) for _ in range(samples)]
        per = [_video_scores(p, b["future"], lpips) for p in sampled]
        # the tokenizer's own reconstruction of the true future: the ceiling of every score
        recon = to_px(model.encode(b["future"]))
        scores.setdefault("PSNR_tokenizer", []).append(psnr(recon.flatten(0, 1), b["future"].flatten(0, 1)).view(len(chunk), -1).mean(1))
        for name in per[0]:
            stack = torch.stack([s[name] for s in per])  # (N, n)
            scores.setdefault(name, []).append(aggregate_samples(stack, aggregate, _HIGHER_IS_BETTER[name]))
        if fvd is not None:
            real_videos.append(torch.cat([b["context"], b["future"]], 1))
            fake_videos.append(torch.cat([b["context"], sampled[0]], 1))
    model.train(was_training)
    arc, de = arc_delta_from_sums(arc_acc), drift_energy_from_sums(de_acc)
    table = {
        "ARC_ref": arc["arc_ref"],
        "ARC_inv": arc["arc_inv"],
        "DE": de["de"],
        "DE_mse": de["de_mse"],
        **{name: float(torch.cat(v).mean()) for name, v in scores.items()},
        "n_clips": len(clips),
        "horizon": horizon,
        "arc_pairs": arc["n"],
        "arc_pairs_excluded": arc["n_excluded"],
        "samples": samples,
        "aggregate": "greedy" if samples == 1 else aggregate,
    }
    if fvd is not None:
        table["FVD"] = float(fvd(torch.cat(real_videos), torch.cat(fake_videos)))
    return table


@torch.no_grad()
def save_rollout_grid(model: CoCoWorldModel, dataset, clips: torch.Tensor, path: str | os.PathLike) -> Path:
    """For each clip three rows: true frames, the rollout under the factual actions and the
    rollout under the zero action; columns: ``s_t`` then ``t+1 .. t+K``."""
    was_training = model.training
    model.eval()
    c = model.config.context_frames
    b = clip_batch(dataset, clips, c)
    ctx = model.encode(b["context"])
    act = b["actions"].to(model.device)
    ref = VideoTokenizer.to_uint8(model.decode(rollout(model, ctx, act))).cpu()
    zero = VideoTokenizer.to_uint8(model.decode(rollout(model, ctx, model.algebra.zero_action(act)))).cpu()
    rows, labels = [], []
    for i in range(len(clips)):
        for name, frames in (("true", b["future"][i]), ("pred", ref[i]), ("zero a", zero[i])):
            rows.append(torch.cat([b["current"][i][None], frames], 0))
            labels.append(f"{i}: {name}")
    model.train(was_training)
    k = b["future"].shape[1]
    return save_frame_grid(torch.stack(rows), path, row_labels=labels, col_labels=["s_t", *[f"t+{j + 1}" for j in range(k)]],
                           title="rollouts: truth, factual actions, zero action")

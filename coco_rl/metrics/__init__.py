"""Controllability (ARC, DE), the agent count of Mini-SSMB frames, and video metrics."""

from .agent import agent_kept, count_agents
from .controllability import (
    arc_branch,
    arc_branch_correct,
    arc_branch_sums,
    arc_delta,
    arc_delta_sums,
    drift_energy,
    drift_energy_sums,
    evaluate_controllability,
)
from .fvd import feature_statistics, frechet_distance
from .i3d import I3DFeatures, InceptionI3d
from .lpips import LPIPS
from .video import aggregate_samples, psnr, ssim

__all__ = [
    "agent_kept",
    "count_agents",
    "arc_branch",
    "arc_branch_correct",
    "arc_branch_sums",
    "arc_delta",
    "arc_delta_sums",
    "drift_energy",
    "drift_energy_sums",
    "evaluate_controllability",
    # video metrics; the functions lpips() and fvd() stay in their modules
    # (coco_rl.metrics.lpips.lpips, coco_rl.metrics.fvd.fvd) so they do not shadow them
    "I3DFeatures",
    "InceptionI3d",
    "LPIPS",
    "aggregate_samples",
    "feature_statistics",
    "frechet_distance",
    "psnr",
    "ssim",
]

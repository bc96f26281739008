"""Controllability (ARC, DE) and video metrics."""

from .controllability import (
    arc_branch,
    arc_branch_sums,
    arc_delta,
    arc_delta_sums,
    drift_energy,
    drift_energy_sums,
    evaluate_controllability,
)

__all__ = [
    "arc_branch",
    "arc_branch_sums",
    "arc_delta",
    "arc_delta_sums",
    "drift_energy",
    "drift_energy_sums",
    "evaluate_controllability",
]

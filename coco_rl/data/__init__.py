"""Datasets: Mini-SSMB (generated here), trajectory datasets (MetaWorld, converted BAIR /
RoboNet / VP2 files), safe on-disk storage helpers."""

from .datasets import open_dataset
from .mini_ssmb import MiniSSMB, MiniSSMBConfig, make_mini_ssmb
from .storage import DatasetError
from .trajectories import TrajectoryDataset, make_trajectory, write_trajectories

__all__ = ["MiniSSMB", "MiniSSMBConfig", "make_mini_ssmb", "DatasetError", "TrajectoryDataset",
           "make_trajectory", "write_trajectories", "collect_metaworld", "PAPER_TASKS", "open_dataset"]


def __getattr__(name: str):
    # imported on first use: ``python -m coco_rl.data.metaworld`` (the collection command) would
    # otherwise find its own module already imported by this package and warn (runpy)
    if name in ("collect_metaworld", "PAPER_TASKS"):
        from . import metaworld

        return getattr(metaworld, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""Datasets: Mini-SSMB (generated here), trajectory datasets (MetaWorld, converted BAIR /
RoboNet / VP2 files), safe on-disk storage helpers."""

from .datasets import open_dataset
from .metaworld import PAPER_TASKS, collect_metaworld
from .mini_ssmb import MiniSSMB, MiniSSMBConfig, make_mini_ssmb
from .storage import DatasetError
from .trajectories import TrajectoryDataset, make_trajectory, write_trajectories

__all__ = ["MiniSSMB", "MiniSSMBConfig", "make_mini_ssmb", "DatasetError", "TrajectoryDataset",
           "make_trajectory", "write_trajectories", "collect_metaworld", "PAPER_TASKS", "open_dataset"]

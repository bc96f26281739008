"""Datasets: Mini-SSMB (generated here), safe on-disk storage helpers."""

from .mini_ssmb import MiniSSMB, MiniSSMBConfig, make_mini_ssmb
from .storage import DatasetError

__all__ = ["MiniSSMB", "MiniSSMBConfig", "make_mini_ssmb", "DatasetError"]

"""Open any dataset folder the library writes: Mini-SSMB or a trajectory dataset.

Examples:
    >>> import tempfile
    >>> from coco_rl.data import make_mini_ssmb
    >>> from coco_rl.data.datasets import open_dataset
    >>> root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=10, n_test=5, progress=False)
    >>> open_dataset(root, "test")
    MiniSSMB(root='...', split='test', n_states=5)
    >>> open_dataset(root.parent / "nothing")
    Traceback (most recent call last):
    ...
    coco_rl.data.storage.DatasetError: no dataset at ...
"""

from __future__ import annotations

import os
from pathlib import Path

from .mini_ssmb import FORMAT as MINI_SSMB_FORMAT
from .mini_ssmb import MiniSSMB
from .storage import DatasetError, load_metadata
from .trajectories import FORMAT as TRAJECTORY_FORMAT
from .trajectories import TrajectoryDataset

__all__ = ["open_dataset"]


def open_dataset(root: str | os.PathLike, split: str = "train", *, fallback: str | None = None):
    """The ``split`` of the dataset at ``root``: a :class:`MiniSSMB` or a
    :class:`TrajectoryDataset`, told apart by its metadata. A trajectory dataset without
    ``split`` opens ``fallback`` instead when one is given."""
    root = Path(root)
    meta = load_metadata(root)
    fmt = meta.get("format")
    if fmt == MINI_SSMB_FORMAT:
        return MiniSSMB(root, split)
    if fmt == TRAJECTORY_FORMAT:
        if fallback is not None and split not in meta.get("splits", {}):
            split = fallback
        return TrajectoryDataset(root, split)
    raise DatasetError(f"{root / 'metadata.json'}: format {fmt!r} is neither {MINI_SSMB_FORMAT!r} nor {TRAJECTORY_FORMAT!r}")

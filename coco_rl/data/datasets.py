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


def open_dataset(root: str | os.PathLike, split: str = "train", *, needed_by: str = ""):
    """The ``split`` of the dataset at ``root``: a :class:`MiniSSMB` or a
    :class:`TrajectoryDataset`, told apart by its metadata. A missing split raises
    :class:`DatasetError` saying how to write one (``needed_by``: what asked for it, named
    in the message); no other split stands in for it.

    Examples:
        >>> import tempfile, torch
        >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories
        >>> traj = make_trajectory(torch.zeros(3, 3, 8, 8, dtype=torch.uint8), torch.zeros(2, 4))
        >>> root = write_trajectories(tempfile.mkdtemp() + "/t", {"train": [traj], "test": [traj]}, source="toy")
        >>> open_dataset(root, "val", needed_by="the curves")
        Traceback (most recent call last):
        ...
        coco_rl.data.storage.DatasetError: .../t has no 'val' split (it has ['test', 'train']), needed by the curves: ...
    """
    root = Path(root)
    meta = load_metadata(root)
    fmt = meta.get("format")
    if fmt == MINI_SSMB_FORMAT:
        return MiniSSMB(root, split)
    if fmt == TRAJECTORY_FORMAT:
        splits = meta.get("splits", {})
        if split not in splits:
            raise DatasetError(
                f"{root} has no {split!r} split (it has {sorted(splits)})"
                + (f", needed by {needed_by}" if needed_by else "")
                + f": write the dataset with one (write_trajectories(root, {{..., {split!r}: trajectories}}); "
                f"MetaWorld: python -m coco_rl.data.metaworld --{split}-episodes N; converted files: "
                f"python -m coco_rl.data.readers convert --{split}-fraction F)")
        return TrajectoryDataset(root, split)
    raise DatasetError(f"{root / 'metadata.json'}: format {fmt!r} is neither {MINI_SSMB_FORMAT!r} nor {TRAJECTORY_FORMAT!r}")

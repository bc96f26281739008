"""Trajectory datasets on disk: the data contract for continuous-control video data.

MetaWorld collections and converted BAIR / RoboNet / VP2 files all land in one layout: a
folder with one TensorDict memmap per split (``train``; ``test``, scored once by a final
evaluation; ``val``, for the choices made while training: flat transitions ``[N]``, episodes
stored contiguously) and ``metadata.json`` (format, source, action algebra, action layout,
per-split statistics, SHA-256 of every file). The folder is written atomically
(:func:`~coco_rl.data.storage.atomic_directory`) and loading never unpickles.

Per transition:

=====================================================  =====================  ==============================
key                                                    shape / dtype          meaning
=====================================================  =====================  ==============================
``pixels``                                             ``[3, H, W]`` uint8    frame at ``t``
``action``                                             ``[A]`` float32        action at ``t``
``("next", "pixels")``                                 ``[3, H, W]`` uint8    frame at ``t+1``
``("next", "reward" | "done" | "terminated" |          ``[1]``                TorchRL's meaning
"truncated")``
``episode``, ``step``                                  int64                  trajectory id, step in it
=====================================================  =====================  ==============================

Extra per-step entries of the trajectories (``("next", "success")`` for MetaWorld, ...)
are kept as they are.

Examples:
    >>> import tempfile, torch
    >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories, TrajectoryDataset
    >>> frames = torch.zeros(6, 3, 8, 8, dtype=torch.uint8)   # T + 1 frames
    >>> traj = make_trajectory(frames, torch.zeros(5, 4))        # 5 transitions
    >>> root = tempfile.mkdtemp() + "/toy"
    >>> _ = write_trajectories(root, {"train": [traj, traj], "test": [traj]}, source="toy", algebra="metaworld")
    >>> ds = TrajectoryDataset(root, "train")
    >>> len(ds), ds.n_episodes, ds.action_dim, ds.algebra_name
    (10, 2, 4, 'metaworld')
    >>> ds.replay_buffer(batch_size=3, slice_len=2).sample()["pixels"].shape
    torch.Size([3, 2, 3, 8, 8])
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Iterable, Mapping

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from ..actions import PRESETS as ALGEBRAS
from ..io import atomic_directory, write_json
from .storage import DatasetError, file_manifest, open_split, slice_replay_buffer

__all__ = ["make_trajectory", "validate_trajectory", "write_trajectories", "TrajectoryDataset", "FORMAT"]

FORMAT = "coco_rl.trajectories"
FORMAT_VERSION = 1
_REQUIRED = ("pixels", "action", ("next", "pixels"), ("next", "reward"), ("next", "done"),
             ("next", "terminated"), ("next", "truncated"))


def make_trajectory(
    frames: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor | None = None,
    *,
    terminated: bool = False,
    extra: Mapping[str, torch.Tensor] | None = None,
) -> TensorDict:
    """One trajectory in the data contract from ``T + 1`` frames and ``T`` actions.

    Args:
        frames: ``[T + 1, 3, H, W]`` uint8.
        actions: ``[T, A]`` float.
        rewards: ``[T]`` or ``[T, 1]`` (zeros when absent).
        terminated: whether the last transition ends the episode (else it is truncated).
        extra: more ``[T, ...]`` entries; keys given as ``"next.success"`` go under ``"next"``.
    """
    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be uint8 [T+1, 3, H, W], got {frames.dtype} {tuple(frames.shape)}")
    if actions.ndim != 2:
        raise ValueError(f"actions must be [T, A], got {tuple(actions.shape)}")
    t = actions.shape[0]
    if frames.shape[0] != t + 1:
        raise ValueError(f"{frames.shape[0]} frames for {t} actions: a trajectory needs T + 1 frames for T actions")
    if t < 1:
        raise ValueError("a trajectory needs at least one transition")
    rewards = torch.zeros(t, 1) if rewards is None else torch.as_tensor(rewards, dtype=torch.float32).reshape(t, 1)
    last = torch.zeros(t, 1, dtype=torch.bool)
    last[-1] = True
    td = TensorDict(
        {
            "pixels": frames[:-1],
            "action": actions.to(torch.float32),
            "next": {
                "pixels": frames[1:],
                "reward": rewards,
                "done": last.clone(),
                "terminated": last.clone() if terminated else torch.zeros_like(last),
                "truncated": torch.zeros_like(last) if terminated else last.clone(),
            },
        },
        batch_size=[t],
    )
    for key, value in (extra or {}).items():
        nested = tuple(key.split(".")) if "." in key else key
        td.set(nested, torch.as_tensor(value)[:t])
    return td


def validate_trajectory(traj: TensorDict, where: str = "trajectory") -> None:
    """Raise ``ValueError`` naming the entry that breaks the data contract."""
    if traj.batch_dims != 1 or traj.batch_size[0] < 1:
        raise ValueError(f"{where}: batch size must be [T] with T >= 1, got {list(traj.batch_size)}")
    keys = traj.keys(include_nested=True, leaves_only=True)
    for key in _REQUIRED:
        if key not in keys:
            raise ValueError(f"{where}: missing key {key!r}")
    for key in ("pixels", ("next", "pixels")):
        x = traj.get(key)
        if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"{where}: {key!r} must be uint8 [T, 3, H, W], got {x.dtype} {tuple(x.shape)}")
    a = traj.get("action")
    if not a.is_floating_point() or a.ndim != 2:
        raise ValueError(f"{where}: 'action' must be float [T, A], got {a.dtype} {tuple(a.shape)}")
    if not torch.isfinite(a).all():
        raise ValueError(f"{where}: 'action' holds non-finite values")


def _split_stats(td: TensorDict, n_episodes: int) -> dict:
    a = td["action"].to(torch.float64)
    return {
        "n_transitions": td.batch_size[0],
        "n_episodes": n_episodes,
        "mean_episode_length": td.batch_size[0] / max(n_episodes, 1),
        "frame_shape": list(td["pixels"].shape[1:]),
        "action_dim": a.shape[-1],
        "action_mean": a.mean(0).tolist(),
        "action_std": a.std(0).tolist() if a.shape[0] > 1 else [0.0] * a.shape[-1],
        "action_min": a.min(0).values.tolist(),
        "action_max": a.max(0).values.tolist(),
        "mean_reward": float(td["next", "reward"].to(torch.float64).mean()),
        "n_terminated_episodes": int(td["next", "terminated"].sum()),
    }


def write_trajectories(
    root: str | os.PathLike,
    splits: Mapping[str, Iterable[TensorDict]],
    *,
    source: str,
    algebra: str | None = None,
    info: Mapping | None = None,
    overwrite: bool = False,
    chunk_bytes: int = 1 << 30,
) -> Path:
    """Write ``{split: trajectories}`` as a trajectory dataset at ``root`` (atomically).

    Args:
        root: target folder; written under a temporary name and renamed when complete.
        splits: per split, an iterable of ``[T]`` TensorDicts in the data contract
            (:func:`make_trajectory` builds one). All must share keys, frame shape and action size.
        source: where the data came from (``"metaworld"``, ``"bair"``, ...), recorded in the metadata.
        algebra: the action algebra of the actions (a key of :data:`coco_rl.actions.PRESETS`:
            ``"metaworld"``, ``"bair"``, ``"robonet"``), recorded as ``metadata["algebra"]`` so a
            trainer builds the right model without a table of sources; ``None`` records that
            no preset fits (the trainer then needs ``algebra=NAME``).
        info: more JSON-serialisable metadata (collection parameters, source files, ...).
        overwrite: replace an existing dataset.
        chunk_bytes: trajectories are gathered in memory up to about this many bytes, then
            spilled to disk, so a split larger than memory (all of BAIR) can be written.
    """
    root = Path(root)
    if algebra is not None and algebra not in ALGEBRAS:
        raise ValueError(f"algebra={algebra!r}: not an action algebra; presets are {sorted(ALGEBRAS)} (or None)")
    with atomic_directory(root, overwrite=overwrite) as tmp:
        stats, spec = {}, None
        for split, trajectories in splits.items():
            parts, chunks, held, n_traj = [], [], 0, 0
            for i, traj in enumerate(trajectories):
                validate_trajectory(traj, f"{split} trajectory {i}")
                this = {k: (tuple(v.shape[1:]), v.dtype) for k, v in traj.items(include_nested=True, leaves_only=True)
                        if k not in ("episode", "step")}
                if spec is None:
                    spec = this
                    _check_action_dim(algebra, traj["action"].shape[-1])
                elif this != spec:
                    raise ValueError(f"{split} trajectory {i}: keys/shapes/dtypes {this} differ from the first trajectory's {spec}")
                traj = traj.exclude("episode", "step").clone()
                t = traj.batch_size[0]
                traj["episode"] = torch.full((t,), i, dtype=torch.long)
                traj["step"] = torch.arange(t)
                parts.append(traj)
                n_traj += 1
                held += traj.bytes()
                if held >= chunk_bytes:
                    chunks.append(torch.cat(parts, 0).memmap_(tmp / ".chunks" / f"{split}_{len(chunks)}"))
                    parts, held = [], 0
            if not n_traj:
                raise ValueError(f"split {split!r} has no trajectories")
            if parts:
                chunks.append(torch.cat(parts, 0))
            td = chunks[0].memmap_(tmp / split) if len(chunks) == 1 else _concat_on_disk(chunks, tmp / split)
            shutil.rmtree(tmp / ".chunks", ignore_errors=True)
            stats[split] = _split_stats(td, n_traj)
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "source": source,
            "algebra": algebra,
            "info": dict(info or {}),
            "splits": stats,
            "files": file_manifest(tmp),
        }
        write_json(tmp / "metadata.json", meta, sort_keys=True, default=str)
    return root


def _check_action_dim(algebra: str | None, dim: int) -> None:
    expected = getattr(ALGEBRAS[algebra], "dim", None) if algebra is not None else None
    if expected is not None and expected != dim:
        raise ValueError(f"algebra={algebra!r} takes {expected}-D actions, the trajectories have {dim}-D ones")


def _concat_on_disk(chunks: list[TensorDict], prefix: Path) -> TensorDict:
    """``torch.cat(chunks)`` written into a memmap at ``prefix`` one chunk at a time."""
    total = sum(c.batch_size[0] for c in chunks)
    td = TensorDict({}, batch_size=[total])
    td.memmap_(prefix)
    for key, value in chunks[0].items(include_nested=True, leaves_only=True):
        td.make_memmap(key, shape=(total, *value.shape[1:]), dtype=value.dtype)
    start = 0
    for chunk in chunks:
        n = chunk.batch_size[0]
        td[start : start + n].update_(chunk)
        start += n
    return td


class TrajectoryDataset:
    """One split of a trajectory dataset written by :func:`write_trajectories`.

    Args:
        root: the dataset folder.
        split: a split name present in the metadata (``"train"``, ``"test"``, ``"val"``, ...).
        verify: check every file's SHA-256 (sizes are always checked).
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", *, verify: bool = True):
        self.root = Path(root)
        self.split = split
        self.metadata, self.data = open_split(self.root, split, FORMAT, FORMAT_VERSION, "n_transitions", verify)
        starts = torch.nonzero(self.data["step"] == 0).squeeze(-1)
        self._starts = starts  # (E,)
        self._ends = torch.cat([starts[1:], torch.tensor([len(self)])])  # (E,) exclusive

    def __len__(self) -> int:
        return self.data.batch_size[0]

    def __repr__(self) -> str:
        return (f"TrajectoryDataset(root={str(self.root)!r}, split={self.split!r}, source={self.source!r}, "
                f"n_transitions={len(self)}, n_episodes={self.n_episodes})")

    @property
    def stats(self) -> dict:
        return self.metadata["splits"][self.split]

    @property
    def source(self) -> str:
        return self.metadata["source"]

    @property
    def algebra_name(self) -> str:
        """The action algebra recorded in the metadata (a key of :data:`coco_rl.actions.PRESETS`)."""
        path = self.root / "metadata.json"
        if "algebra" not in self.metadata:
            # written before datasets recorded it: guessing from ``source`` would pick the wrong
            # model for any source a table does not list, so ask instead
            raise DatasetError(
                f"{path} has no 'algebra' field (written before datasets recorded their action algebra; "
                f"source {self.source!r}): add \"algebra\": NAME to it, NAME one of {sorted(ALGEBRAS)}, "
                "or pass data.algebra=NAME to the trainer")
        name = self.metadata["algebra"]
        if name is None:
            raise DatasetError(f"{path} records no action algebra (\"algebra\": null, source {self.source!r}): "
                               f"pass data.algebra=NAME to the trainer, NAME one of {sorted(ALGEBRAS)}")
        if name not in ALGEBRAS:
            raise DatasetError(f"{path}: algebra {name!r} is not one of {sorted(ALGEBRAS)}")
        return name

    @property
    def n_episodes(self) -> int:
        return len(self._starts)

    @property
    def action_dim(self) -> int:
        return self.data["action"].shape[-1]

    def episode(self, i: int) -> TensorDict:
        """The ``i``-th trajectory ``[T]`` (memory-mapped view)."""
        if not 0 <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range [0, {self.n_episodes})")
        return self.data[int(self._starts[i]):int(self._ends[i])]

    def frames(self, i: int) -> torch.Tensor:
        """The ``T + 1`` frames of episode ``i``: ``[T + 1, 3, H, W]`` uint8."""
        ep = self.episode(i)
        return torch.cat([ep["pixels"], ep["next", "pixels"][-1:]], 0)

    def context(self, index: torch.Tensor, frames: int) -> torch.Tensor:
        """The ``frames`` frames ending in ``s_t`` of the transitions at storage ``index [n]``,
        the episode's first frame repeated before it began: ``[n, frames, 3, H, W]`` uint8.

        Examples:
            >>> import tempfile, torch
            >>> px = torch.arange(4, dtype=torch.uint8).view(4, 1, 1, 1).expand(4, 3, 8, 8)
            >>> root = write_trajectories(tempfile.mkdtemp() + "/d", {"test": [make_trajectory(px, torch.zeros(3, 4))]},
            ...                           source="toy")
            >>> TrajectoryDataset(root, "test").context(torch.tensor([0, 2]), 2)[:, :, 0, 0, 0].tolist()
            [[0, 0], [1, 2]]
        """
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        index = torch.as_tensor(index, dtype=torch.long)
        first = self._starts[torch.searchsorted(self._starts, index.contiguous(), right=True) - 1]  # (n,)
        idx = torch.maximum(index[:, None] + torch.arange(1 - frames, 1), first[:, None])  # (n, frames)
        return self.data["pixels"][idx.flatten()].view(*idx.shape, *self.data["pixels"].shape[1:])

    def replay_buffer(self, batch_size: int, slice_len: int = 2, *, strict_length: bool = True,
                      **sampler_kwargs) -> TensorDictReplayBuffer:
        """A TorchRL replay buffer of ``[batch_size, slice_len]`` clips inside episodes
        (``SliceSampler``, ``batch_time`` layout)."""
        return slice_replay_buffer(self.data, batch_size, slice_len, strict_length, **sampler_kwargs)

    def clips(self, length: int, stride: int | None = None) -> torch.Tensor:
        """``[n, length]`` storage indices of every window of ``length`` transitions inside an
        episode (``stride`` defaults to ``length``: non-overlapping), for evaluation."""
        stride = stride or length
        out = []
        for s, e in zip(self._starts.tolist(), self._ends.tolist()):
            for begin in range(s, e - length + 1, stride):
                out.append(torch.arange(begin, begin + length))
        if not out:
            raise ValueError(f"no episode of {self.root}/{self.split} has {length} transitions")
        return torch.stack(out)

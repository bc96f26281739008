"""Safe on-disk datasets: atomic folder writes, checksums, validated memmap loading.

Every dataset the library writes (Mini-SSMB, later MetaWorld trajectories) is a folder
holding a TensorDict memmap plus ``metadata.json``. The folder is built under a
temporary name next to its target and renamed only when complete
(:func:`coco_rl.io.atomic_directory`), so an interrupted run never leaves something that
looks like a dataset. Loading checks the metadata, the
size and (by default) the SHA-256 of every file before mapping it, and never unpickles
(``allow_pickle=False``).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage

from ..io import read_json, sha256_file

__all__ = [
    "DatasetError",
    "file_manifest",
    "verify_manifest",
    "load_metadata",
    "read_metadata",
    "load_memmap_checked",
    "open_split",
    "slice_replay_buffer",
]


class DatasetError(RuntimeError):
    """A dataset on disk is missing, partial or corrupt; the message names the file."""


def file_manifest(root: str | os.PathLike, exclude: tuple[str, ...] = ("metadata.json",)) -> dict:
    """``{relative path: {"bytes": n, "sha256": hex}}`` for every file under ``root``."""
    root = Path(root)
    out = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        if rel in exclude:
            continue
        out[rel] = {"bytes": path.stat().st_size, "sha256": sha256_file(path)}
    return out


def verify_manifest(root: str | os.PathLike, manifest: dict, checksums: bool = True) -> None:
    """Raise :class:`DatasetError` naming the first missing, truncated or altered file."""
    root = Path(root)
    for rel, info in manifest.items():
        path = root / rel
        if not path.is_file():
            raise DatasetError(f"dataset file missing: {path}")
        size = path.stat().st_size
        if size != info["bytes"]:
            raise DatasetError(
                f"dataset file {path} has {size} bytes, the metadata records {info['bytes']}: "
                "partial or truncated; regenerate the dataset"
            )
        if checksums and sha256_file(path) != info["sha256"]:
            raise DatasetError(f"dataset file {path} fails its SHA-256 check: corrupt; regenerate the dataset")


def load_metadata(root: str | os.PathLike) -> dict:
    """``root/metadata.json`` parsed, with a :class:`DatasetError` when it is missing or not JSON."""
    root = Path(root)
    meta_path = root / "metadata.json"
    if not meta_path.is_file():
        hint = ""
        leftovers = sorted(root.parent.glob(f".{root.name}.tmp-*")) if root.parent.exists() else []
        if leftovers:
            hint = f" (an interrupted generation left {leftovers[0]}; delete it and regenerate)"
        raise DatasetError(f"no dataset at {root}: {meta_path} not found{hint}")
    return read_json(meta_path, error=DatasetError)


def read_metadata(root: str | os.PathLike, expected_format: str, version: int) -> dict:
    meta = load_metadata(root)
    meta_path = Path(root) / "metadata.json"
    if meta.get("format") != expected_format:
        raise DatasetError(f"{meta_path}: format {meta.get('format')!r}, expected {expected_format!r}")
    if meta.get("format_version") != version:
        raise DatasetError(
            f"{meta_path}: format_version {meta.get('format_version')!r}, this library reads {version}"
        )
    return meta


def load_memmap_checked(path: str | os.PathLike) -> TensorDict:
    """Map a TensorDict memmap folder read-only without unpickling anything."""
    path = Path(path)
    try:
        return TensorDict.load_memmap(path, allow_pickle=False)
    except Exception as err:  # tensordict raises several types for broken folders
        raise DatasetError(f"cannot load the memmap at {path}: {type(err).__name__}: {err}") from err


def open_split(root: Path, split: str, fmt: str, version: int, count_key: str, verify: bool) -> tuple[dict, TensorDict]:
    """Metadata and the checked memmap of one split: every file verified against the
    manifest and the length against ``metadata["splits"][split][count_key]``."""
    meta = read_metadata(root, fmt, version)
    splits = meta.get("splits", {})
    if split not in splits:
        raise DatasetError(f"{root / 'metadata.json'} has no {split!r} split; it has {sorted(splits)}")
    files = {k: v for k, v in meta["files"].items() if k.startswith(f"{split}/")}
    verify_manifest(root, files, checksums=verify)
    data = load_memmap_checked(root / split)
    expected = splits[split][count_key]
    if data.batch_size != torch.Size([expected]):
        raise DatasetError(f"{root / split}: {data.batch_size[0]} entries, metadata says {expected} {count_key[2:]}")
    return meta, data


def slice_replay_buffer(data: TensorDict, batch_size: int, slice_len: int, strict_length: bool = True,
                        **sampler_kwargs) -> TensorDictReplayBuffer:
    """A TorchRL replay buffer over ``data`` sampling ``[batch_size, slice_len]`` clips that
    never cross an episode boundary (``SliceSampler`` on ``"episode"``, ``batch_time`` layout)."""
    if slice_len < 1 or batch_size < 1:
        raise ValueError(f"batch_size and slice_len must be positive, got {batch_size}, {slice_len}")
    sampler = SliceSampler(slice_len=slice_len, traj_key="episode", strict_length=strict_length,
                           output_layout="batch_time", cache_values=True, **sampler_kwargs)
    return TensorDictReplayBuffer(storage=TensorStorage(data), sampler=sampler, batch_size=batch_size * slice_len)

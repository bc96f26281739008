"""Atomic writes, SHA-256 checksums, JSON files and the state-dict check, in one place,
and the two helpers of resumable studies (a run's folder name, the options two recorded
runs disagree on).

Everything the library writes to disk (datasets, checkpoints, train states, metrics, figures)
goes through :func:`atomic_directory` or :func:`atomic_file`: the content is built under a
temporary name beside its target (``.NAME.tmp-PID-XXXXXX``) and renamed only when complete, so
an interrupted run never leaves something that looks finished. Reading checks what the
writer recorded: :func:`sha256_file` for the bytes, :func:`read_json` for a config, and
:func:`check_state_dict` for the tensor names and shapes a network expects.

This module imports nothing from ``coco_rl``: data, models and metrics all import it, so it
can sit below each of them without an import cycle.

Examples:
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from coco_rl.io import atomic_directory, read_json, sha256_file, write_json
    >>> root = Path(tempfile.mkdtemp())
    >>> with atomic_directory(root / "ds") as tmp:
    ...     _ = (tmp / "x.bin").write_bytes(b"abc")
    >>> sha256_file(root / "ds" / "x.bin")[:16]  # FIPS 180-2 test vector for "abc"
    'ba7816bf8f01cfea'
    >>> read_json(write_json(root / "m.json", {"a": 1}))
    {'a': 1}
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any, Iterator, Mapping

__all__ = [
    "atomic_directory",
    "atomic_file",
    "write_json",
    "read_json",
    "sha256_file",
    "check_state_dict",
    "label_slug",
    "differing_options",
]

_CHUNK = 1 << 22


def _temp_name(target: Path, kind: str) -> Path:
    # the pid says who left it; the random part keeps two writers in one process apart
    stem, suffix = (target.stem, target.suffix) if kind == "file" else (target.name, "")
    return target.parent / f".{stem}.tmp-{os.getpid()}-{secrets.token_hex(3)}{suffix}"


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary folder that becomes ``target`` when the block ends without error.

    On an exception the temporary folder is removed and ``target`` is untouched. An existing
    ``target`` raises ``FileExistsError`` unless ``overwrite``; it is then moved aside before
    the swap, so at every moment the path holds either the old folder or the new one.
    """
    target = Path(target)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} already exists; pass overwrite=True to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(target, "dir")
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if target.exists():
        old = target.parent / f".{target.name}.old-{os.getpid()}-{secrets.token_hex(3)}"
        os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, target)


@contextlib.contextmanager
def atomic_file(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path (same suffix, so writers that infer the format from it work)
    that replaces ``target`` when the block ends without error; on an exception it is removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(target, "file")
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"nothing was written to {tmp} for {target}")
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: str | os.PathLike, obj: Any, **dumps_kwargs) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (``indent=2`` unless given otherwise)."""
    dumps_kwargs.setdefault("indent", 2)
    text = json.dumps(obj, **dumps_kwargs)  # serialise first: a TypeError must not leave a temp file
    path = Path(path)
    with atomic_file(path) as tmp:
        tmp.write_text(text)
    return path


def read_json(path: str | os.PathLike, error: type[Exception] = ValueError, what: str = "file") -> Any:
    """Parse ``path``; a missing file or invalid JSON raises ``error`` naming the path."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} missing: {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{path} is not valid JSON ({err})") from None


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 4 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def _listed(keys: list[str], n: int = 6) -> str:
    return f"{keys[:n]}{'...' if len(keys) > n else ''}"


def check_state_dict(
    given: Mapping[str, Any],
    expected: Mapping[str, Any],
    source: str,
    target: str = "the network",
    error: type[Exception] = ValueError,
) -> None:
    """Raise ``error`` unless ``given`` has exactly the keys of ``expected`` with the same shapes.

    ``expected`` maps names to tensors or shapes. The message names ``source`` and ``target``,
    the missing and unexpected keys (``missing keys [...]``, ``unexpected keys [...]``), or
    every shape mismatch (``wrong shapes: KEY: expected (..), got (..)``).

    Examples:
        >>> import torch
        >>> check_state_dict({"w": torch.zeros(2)}, {"w": (2,)}, "f.safetensors")
        >>> check_state_dict({"w": torch.zeros(3)}, {"w": (2,)}, "f.safetensors")
        Traceback (most recent call last):
        ...
        ValueError: f.safetensors does not match the network: wrong shapes: w: expected (2,), got (3,)
    """
    missing = [k for k in expected if k not in given]
    unexpected = sorted(k for k in given if k not in expected)
    if missing or unexpected:
        raise error(
            f"{source} does not match {target}: {len(missing)} missing keys {_listed(missing)}, "
            f"{len(unexpected)} unexpected keys {_listed(unexpected)}"
        )
    bad = []
    for key, ref in expected.items():
        value = given[key]
        if not hasattr(value, "shape"):
            raise error(f"{source}: {key} is a {type(value).__name__}, not a tensor")
        want = tuple(getattr(ref, "shape", ref))
        if tuple(value.shape) != want:
            bad.append(f"{key}: expected {want}, got {tuple(value.shape)}")
    if bad:
        raise error(f"{source} does not match {target}: wrong shapes: " + "; ".join(bad[:6])
                    + ("..." if len(bad) > 6 else ""))


def label_slug(label: str) -> str:
    """A run label as a folder name: every character but letters and digits becomes ``_``.

    Examples:
        >>> label_slug("coco, cycle from the true frame")
        'coco__cycle_from_the_true_frame'
    """
    return "".join(ch if ch.isalnum() else "_" for ch in label).strip("_")


def differing_options(a: Mapping[str, Any], b: Mapping[str, Any], ignore=(),
                      defaults: Mapping[str, Any] | None = None) -> dict[str, tuple]:
    """``{key: (a's value, b's value)}`` for every key of either option set, other than
    ``ignore``, where they disagree: why a finished run cannot stand for the one asked for.
    A missing key reads as its value in ``defaults`` (an option added after a run was
    recorded ran as its default does), ``None`` where ``defaults`` lacks it too.

    Examples:
        >>> differing_options({"steps": 800, "out": "a"}, {"steps": 400, "out": "b", "lr": 1e-3}, ignore=("out",))
        {'lr': (None, 0.001), 'steps': (800, 400)}
        >>> differing_options({"steps": 800}, {"steps": 800, "lr": 1e-3}, defaults={"lr": 1e-3})
        {}
    """
    skip, base = set(ignore), dict(defaults or {})
    a, b = {**base, **a}, {**base, **b}
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if k not in skip and a.get(k) != b.get(k)}


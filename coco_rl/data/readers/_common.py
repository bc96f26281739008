"""Helpers shared by the readers: the error type, frame resizing and array checks."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..storage import DatasetError

__all__ = ["FormatError", "where", "frames_to_tensor", "actions_to_tensor", "parse_size", "decode_image"]


class FormatError(DatasetError):
    """A user-supplied dataset file is malformed; the message names the file, the record
    (when the file holds several) and what is wrong."""


def where(path: str | os.PathLike, record: int | str | None = None) -> str:
    """``"path"`` or ``"path, record i"`` for error messages."""
    return f"{os.fspath(path)}" if record is None else f"{os.fspath(path)}, record {record}"


def parse_size(image_size: int | Sequence[int] | None) -> tuple[int, int] | None:
    """``64 -> (64, 64)``, ``(48, 64) -> (48, 64)``, ``None`` or ``0`` -> keep the native size."""
    if image_size is None or image_size == 0:
        return None
    if isinstance(image_size, int):
        size = (image_size, image_size)
    else:
        size = tuple(int(s) for s in image_size)
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"image_size must be a positive int or (height, width), got {image_size!r}")
    return size


def frames_to_tensor(frames, image_size: int | Sequence[int] | None = 64, *, resize: str = "auto",
                     bgr: bool = False, what: str = "frames") -> torch.Tensor:
    """``[T, H, W, 3]`` integer images (numpy or torch) -> ``[T, 3, h, w]`` uint8, resized.

    Args:
        frames: ``[T, H, W, 3]`` (or ``[T, H, W, 4]``: alpha dropped) with values in ``[0, 255]``;
            any integer dtype is accepted (some preprocessing scripts save int64 arrays).
        image_size: target ``(h, w)`` (an int for square frames); ``None`` keeps the native size.
        resize: ``"area"`` (box filter), ``"bilinear"`` or ``"bicubic"`` (both with
            ``antialias=True``); ``"auto"`` uses ``"area"`` to shrink and ``"bilinear"`` to enlarge.
        bgr: the channels are stored blue-green-red (flipped to RGB here).
        what: names the array in error messages (``"file.npz: 'image'"``).

    Raises:
        FormatError: wrong rank, channel count, dtype or value range.
    """
    x = torch.as_tensor(np.ascontiguousarray(frames)) if not isinstance(frames, torch.Tensor) else frames
    if x.ndim != 4 or x.shape[-1] not in (3, 4):
        raise FormatError(f"{what}: expected images [T, H, W, 3], got shape {tuple(x.shape)}")
    if x.dtype == torch.bool or x.is_floating_point() or x.is_complex():
        raise FormatError(f"{what}: expected uint8 images, got dtype {x.dtype}")
    if x.dtype != torch.uint8:
        lo, hi = (int(x.min()), int(x.max())) if x.numel() else (0, 0)
        if lo < 0 or hi > 255:
            raise FormatError(f"{what}: {x.dtype} images must hold values in [0, 255], found [{lo}, {hi}]")
        x = x.to(torch.uint8)
    x = x[..., :3]
    if bgr:
        x = x.flip(-1)
    x = x.permute(0, 3, 1, 2)
    size = parse_size(image_size)
    if size is None or tuple(x.shape[-2:]) == size:
        return x.contiguous()
    if resize == "auto":
        resize = "area" if size[0] * size[1] <= x.shape[-2] * x.shape[-1] else "bilinear"
    if resize not in ("area", "bilinear", "bicubic"):
        raise ValueError(f"resize must be 'auto', 'area', 'bilinear' or 'bicubic', got {resize!r}")
    kwargs = {} if resize == "area" else {"align_corners": False, "antialias": True}
    out = F.interpolate(x.float(), size=size, mode=resize, **kwargs)
    return out.round_().clamp_(0, 255).to(torch.uint8)


def actions_to_tensor(actions, what: str = "actions") -> torch.Tensor:
    """``[T, A]`` (or ``[T]``, read as ``A = 1``) real array -> float32 tensor; non-finite -> error."""
    a = np.asarray(actions)
    if a.dtype.kind not in "fiub":
        raise FormatError(f"{what}: expected a numeric array, got dtype {a.dtype}")
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise FormatError(f"{what}: expected actions [T, A], got shape {a.shape}")
    t = torch.as_tensor(a.astype(np.float32))
    if not torch.isfinite(t).all():
        raise FormatError(f"{what}: holds non-finite values")
    return t


def decode_image(data: bytes, what: str) -> np.ndarray:
    """One encoded image (JPEG, PNG, ...) -> ``[H, W, 3]`` uint8 RGB (Pillow, else PyAV)."""
    import io

    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow ships with most installs
        Image = None
    try:
        if Image is not None:
            with Image.open(io.BytesIO(data)) as im:
                return np.asarray(im.convert("RGB"))
        import av

        with av.open(io.BytesIO(data)) as container:
            for frame in container.decode(video=0):
                return frame.to_ndarray(format="rgb24")
        raise ValueError("no image in the stream")
    except ImportError as e:
        raise ImportError(f"{what}: decoding encoded images needs Pillow or PyAV "
                          "(pip install pillow, or pip install 'coco_rl[robonet]')") from e
    except Exception as e:  # noqa: BLE001 - every decoder failure is a malformed file here
        raise FormatError(f"{what}: cannot decode the encoded image ({type(e).__name__}: {e})") from e


def open_hdf5(h5py, path: str | os.PathLike, what: str):
    """``h5py.File(path, "r")`` with a :class:`FormatError` naming the file when it is not HDF5."""
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise FormatError(f"{what}: not a readable HDF5 file ({e})") from e

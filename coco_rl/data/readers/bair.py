"""BAIR robot pushing (``softmotion30_44k``): the raw TFRecords and iVideoGPT-style ``.npz`` files.

Raw files (``bair_robot_pushing_dataset_v0.tar`` -> ``softmotion30_44k/{train,test}/
traj_<a>_to_<b>.tfrecords``): each record is one trajectory, a serialized
``tf.train.Example`` (TFDS reads the same bytes as a ``SequenceExample`` context) with, for
``t = 0 .. 29``:

========================  =============================================================
key                       value
========================  =============================================================
``{t}/image_aux1/encoded``  bytes_list: 64×64×3 raw uint8 RGB (12,288 bytes, not PNG)
``{t}/image_main/encoded``  bytes_list: the same for the main camera
``{t}/action``              float_list, 4 values
``{t}/endeffector_pos``     float_list, 3 values
========================  =============================================================

``image_aux1`` is the camera used by most video-prediction work (SV2P, SAVP, iVideoGPT), the
default here. Each step stores the frame and the action taken *at* it, so the last of the 30
actions has no next frame: a trajectory here is 30 frames and 29 actions (the last action is
dropped). ``endeffector_pos`` is kept as ``"state"`` (position at ``t``) and
``("next", "state")`` (at ``t + 1``).

Preprocessed files (iVideoGPT's ``datasets/preprocess_bair.py``): one ``.npz`` per trajectory
with ``image`` (main camera), ``aux1_image`` (``[30, 64, 64, 3]``; that script saves them as
int64, accepted here) and ``action`` (``[30, 4]``).
"""

from __future__ import annotations

import math
import os
import zipfile
from typing import Iterator, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from ..trajectories import make_trajectory
from ._common import FormatError, actions_to_tensor, decode_image, frames_to_tensor, where
from .tfrecord import read_examples

__all__ = ["read_bair_tfrecord", "read_bair_npz", "bair_example_to_trajectory", "load_npz", "CAMERAS", "BAIR_FRAMES"]

BAIR_FRAMES = 30
#: camera -> (TFRecord feature name, iVideoGPT npz array)
CAMERAS = {"aux1": ("image_aux1", "aux1_image"), "main": ("image_main", "image")}


def _camera(camera: str) -> tuple[str, str]:
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {sorted(CAMERAS)}, got {camera!r}")
    return CAMERAS[camera]


def _pair(frames: torch.Tensor, actions: torch.Tensor, what: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``T`` frames with ``T`` actions (the last one without a next frame) or ``T - 1`` actions."""
    n, m = frames.shape[0], actions.shape[0]
    if m == n:
        actions = actions[:-1]
    elif m != n - 1:
        raise FormatError(f"{what}: {n} frames and {m} actions; expected {n} or {n - 1} actions")
    if n < 2:
        raise FormatError(f"{what}: {n} frame(s); a trajectory needs at least 2")
    return frames, actions


def _raw_image(data: bytes, what: str) -> np.ndarray:
    n = len(data)
    side = math.isqrt(n // 3) if n % 3 == 0 else 0
    if side and side * side * 3 == n:
        return np.frombuffer(data, dtype=np.uint8).reshape(side, side, 3)
    if data[:8] == b"\x89PNG\r\n\x1a\n" or data[:3] == b"\xff\xd8\xff":
        return decode_image(data, what)
    raise FormatError(f"{what}: {n} bytes is neither a raw square RGB image (3·s² bytes, 12,288 for 64×64) "
                      "nor PNG/JPEG")


def _n_steps(ex: dict, what: str) -> int:
    steps = sorted(int(k.split("/", 1)[0]) for k in ex if k.endswith("/action") and k.split("/", 1)[0].isdigit())
    if not steps:
        raise FormatError(f"{what}: no '{{t}}/action' features; not a BAIR softmotion record "
                          f"(keys: {sorted(ex)[:6]}{' ...' if len(ex) > 6 else ''})")
    if steps != list(range(len(steps))):
        missing = sorted(set(range(steps[-1] + 1)) - set(steps))
        raise FormatError(f"{what}: steps are not contiguous from 0 (missing '{missing[0]}/action')")
    return len(steps)


def _feature(ex: dict, key: str, kind: str, what: str):
    if key not in ex:
        raise FormatError(f"{what}: missing feature {key!r}")
    v = ex[key]
    ok = isinstance(v, list) if kind == "bytes" else isinstance(v, np.ndarray) and v.dtype == np.float32
    if not ok or len(v) == 0:
        got = "empty" if v is None or len(v) == 0 else ("bytes_list" if isinstance(v, list) else f"{v.dtype} list")
        raise FormatError(f"{what}: feature {key!r} must be a non-empty {kind}_list, got {got}")
    return v


def bair_example_to_trajectory(ex: dict, *, camera: str = "aux1", image_size: int | Sequence[int] | None = 64,
                               resize: str = "auto", with_state: bool = True, what: str = "record") -> TensorDict:
    """One parsed BAIR ``Example`` (``{key: value}`` from :func:`~.tfrecord.parse_example`) -> trajectory."""
    feat, _ = _camera(camera)
    n = _n_steps(ex, what)
    images, actions, states = [], [], []
    for t in range(n):
        key = f"{t}/{feat}/encoded"
        images.append(_raw_image(_feature(ex, key, "bytes", what)[0], f"{what}: {key!r}"))
        actions.append(_feature(ex, f"{t}/action", "float", what))
        if with_state:
            states.append(_feature(ex, f"{t}/endeffector_pos", "float", what))
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise FormatError(f"{what}: frames of different shapes {sorted(shapes)}")
    if len({a.shape for a in actions}) != 1:
        raise FormatError(f"{what}: actions of different sizes {sorted({a.shape[0] for a in actions})}")
    frames = frames_to_tensor(np.stack(images), image_size, resize=resize, what=what)
    frames, acts = _pair(frames, actions_to_tensor(np.stack(actions), what), what)
    extra = None
    if with_state:
        if len({s.shape for s in states}) != 1:
            raise FormatError(f"{what}: endeffector_pos of different sizes")
        st = torch.as_tensor(np.stack(states))
        extra = {"state": st[:-1], "next.state": st[1:]}
    return make_trajectory(frames, acts, extra=extra)


def read_bair_tfrecord(path: str | os.PathLike, *, camera: str = "aux1", image_size: int | Sequence[int] | None = 64,
                       resize: str = "auto", with_state: bool = True, verify: bool = True) -> Iterator[TensorDict]:
    """The trajectories of one raw BAIR ``softmotion30_44k`` TFRecord file.

    Args:
        path: a ``traj_<a>_to_<b>.tfrecords`` file.
        camera: ``"aux1"`` (default, the usual benchmark camera) or ``"main"``.
        image_size: target frame size (64 keeps BAIR's native size); ``None`` keeps it.
        resize: see :func:`~coco_rl.data.readers._common.frames_to_tensor`.
        with_state: keep ``endeffector_pos`` as ``"state"`` / ``("next", "state")``.
        verify: check the TFRecord CRCs.

    Yields:
        ``[29]`` trajectories (30 frames, the first 29 actions).

    Raises:
        FormatError: framing, CRC or feature errors, naming the file and record index.
    """
    _camera(camera)
    for i, ex in enumerate(read_examples(path, verify=verify)):
        yield bair_example_to_trajectory(ex, camera=camera, image_size=image_size, resize=resize,
                                         with_state=with_state, what=where(path, i))


def load_npz(path: str | os.PathLike, keys: Sequence[str | tuple[str, ...]]) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` file, without unpickling.

    Args:
        keys: the required arrays; a tuple names alternatives (the first present one is loaded).

    Raises:
        FormatError: unreadable file, object arrays, or a missing array (listing those present).
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            present = set(z.files)
            out = {}
            for k in keys:
                alts = (k,) if isinstance(k, str) else tuple(k)
                found = next((a for a in alts if a in present), None)
                if found is None:
                    name = repr(alts[0]) if len(alts) == 1 else f"one of {list(alts)}"
                    raise FormatError(f"{where(path)}: missing array {name}; the file has {sorted(present)}")
                out[found] = z[found]
            return out
    except FormatError:
        raise
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise FormatError(f"{where(path)}: holds object arrays (pickled data), which are not loaded") from e
        raise FormatError(f"{where(path)}: cannot read the .npz ({e})") from e
    except (OSError, EOFError, zipfile.BadZipFile) as e:
        raise FormatError(f"{where(path)}: not a readable .npz file ({type(e).__name__}: {e})") from e


def read_bair_npz(path: str | os.PathLike, *, camera: str = "aux1", image_size: int | Sequence[int] | None = 64,
                  resize: str = "auto") -> Iterator[TensorDict]:
    """The trajectory of one iVideoGPT-preprocessed BAIR ``.npz`` (``image``/``aux1_image``, ``action``).

    Yields:
        one trajectory; ``T`` frames with ``T`` actions give ``T - 1`` transitions (the last
        action is dropped), ``T`` frames with ``T - 1`` actions are used as they are.
    """
    _, key = _camera(camera)
    arrays = load_npz(path, [key, "action"])
    what = where(path)
    frames = frames_to_tensor(arrays[key], image_size, resize=resize, what=f"{what}: {key!r}")
    frames, acts = _pair(frames, actions_to_tensor(arrays["action"], f"{what}: 'action'"), what)
    yield make_trajectory(frames, acts)

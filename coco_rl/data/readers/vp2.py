"""VP² (Tian, Finn & Wu, "A Control-Centric Benchmark for Video Prediction", ICLR 2023)
training data: robosuite and RoboDesk trajectories.

The released datasets (https://purl.stanford.edu/cw843qn4148) are robomimic-style HDF5 files
(VP²'s ``scripts/slice_hdf5_dataset.py`` and iVideoGPT's ``datasets/preprocess_vp2.py``
read them this way)::

    data/                       attrs: env_args (JSON), total
        demo_{i}/actions        [T, A] float   (A = 4 for robosuite, 5 for RoboDesk; in [-1, 1])
        demo_{i}/obs/<cam>      [T, H, W, 3] uint8 frame at t (before actions[t])
        demo_{i}/next_obs/<cam> [T, H, W, 3] uint8 frame at t + 1 (robomimic; optional here)
        demo_{i}/rewards        [T] (optional)
    mask/train, mask/valid      byte strings naming the demos of each split

``<cam>`` is ``agentview_shift_2_image`` for robosuite and ``camera_image`` for RoboDesk;
they are picked automatically (or name one with ``camera=``). With ``next_obs`` a demo gives
``T`` transitions (``obs`` + the last ``next_obs`` frame); without it, ``T - 1`` (the last
action is dropped).

Also read: one ``.npz`` per trajectory, as iVideoGPT's ``preprocess_vp2.py`` writes them
(``image`` ``[T, H, W, 3]``, ``action`` ``[T, A]``), or with the array names ``rgb`` /
``images`` / ``obs/rgb`` and ``actions``; ``T`` or ``T - 1`` actions for ``T`` frames
(an assumed layout for hand-made files, documented in ``docs/formats.md``).
"""

from __future__ import annotations

import os
import re
from typing import Iterator, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from ..trajectories import make_trajectory
from ._common import FormatError, actions_to_tensor, frames_to_tensor, open_hdf5, where
from .bair import _pair, load_npz

__all__ = ["read_vp2", "read_vp2_hdf5", "read_vp2_npz", "KNOWN_CAMERAS"]

#: obs keys of the VP² datasets, tried in this order when ``camera`` is not given
KNOWN_CAMERAS = ("agentview_shift_2_image", "camera_image")
NPZ_IMAGE_KEYS = ("image", "rgb", "images", "obs/rgb")
NPZ_ACTION_KEYS = ("action", "actions")


def _demo_key(name: str):
    m = re.search(r"(\d+)$", name)
    return (0, int(m.group(1)), name) if m else (1, 0, name)


def _pick_camera(obs, camera: str | None, what: str) -> str:
    keys = list(obs.keys())
    if camera is not None:
        for k in (camera, f"{camera}_image"):
            if k in obs:
                return k
        raise FormatError(f"{what}: no obs {camera!r}; obs keys are {sorted(keys)}")
    for k in KNOWN_CAMERAS:
        if k in obs:
            return k
    rgb = [k for k in keys if k.endswith("image") and obs[k].ndim == 4 and obs[k].shape[-1] == 3]
    if len(rgb) == 1:
        return rgb[0]
    raise FormatError(f"{what}: cannot tell which obs key holds the frames ({sorted(keys)}); pass camera=")


def read_vp2_hdf5(path: str | os.PathLike, *, camera: str | None = None, mask: str | None = None,
                  image_size: int | Sequence[int] | None = 64, resize: str = "auto",
                  with_rewards: bool = True) -> Iterator[TensorDict]:
    """The trajectories (one per ``data/demo_*``, in numeric order) of a VP² HDF5 file.

    Args:
        path: the ``.hdf5`` file.
        camera: obs key of the frames (``"agentview_shift_2_image"``, ``"camera_image"``, or
            without the ``_image`` suffix); ``None`` picks it.
        mask: read only the demos listed in ``mask/<mask>`` (``"train"``, ``"valid"``).
        image_size: target frame size (the released frames are 256×256); ``None`` keeps it.
        resize: see :func:`~coco_rl.data.readers._common.frames_to_tensor`.
        with_rewards: keep ``rewards`` when the demo has them (else zeros).

    Raises:
        FormatError: no ``data`` group, a missing mask, demo without actions or frames, ...
    """
    try:
        import h5py
    except ImportError as e:
        raise ImportError("reading VP2 .hdf5 files needs h5py (pip install 'coco_rl[robonet]')") from e
    what = where(path)
    with open_hdf5(h5py, path, what) as f:
        if "data" not in f:
            raise FormatError(f"{what}: no 'data' group (top level has {sorted(f.keys())}); not a robomimic/VP2 file")
        names = sorted(f["data"].keys(), key=_demo_key)
        if mask is not None:
            if f"mask/{mask}" not in f:
                have = sorted(f["mask"].keys()) if "mask" in f else []
                raise FormatError(f"{what}: no 'mask/{mask}' (masks: {have or 'none'})")
            listed = [m.decode() if isinstance(m, bytes) else str(m) for m in f[f"mask/{mask}"][()]]
            missing = [m for m in listed if m not in f["data"]]
            if missing:
                raise FormatError(f"{what}: 'mask/{mask}' names demos not in 'data': {missing[:5]}")
            names = sorted(listed, key=_demo_key)
        for name in names:
            demo = f["data"][name]
            rec = f"{what}, demo {name!r}"
            if "actions" not in demo:
                raise FormatError(f"{rec}: missing 'actions'")
            if "obs" not in demo:
                raise FormatError(f"{rec}: missing 'obs'")
            cam = _pick_camera(demo["obs"], camera, rec)
            frames = demo["obs"][cam][()]
            actions = actions_to_tensor(demo["actions"][()], f"{rec}: 'actions'")
            rewards = np.asarray(demo["rewards"][()], dtype=np.float32).reshape(-1) \
                if with_rewards and "rewards" in demo else None
            if "next_obs" in demo and cam in demo["next_obs"] and len(frames) == actions.shape[0]:
                frames = np.concatenate([frames, demo["next_obs"][cam][-1:]], 0)
            frames_t = frames_to_tensor(frames, image_size, resize=resize, what=f"{rec}: obs {cam!r}")
            frames_t, acts = _pair(frames_t, actions, rec)
            if rewards is not None:
                if rewards.shape[0] < acts.shape[0]:
                    raise FormatError(f"{rec}: {rewards.shape[0]} rewards for {acts.shape[0]} actions")
                rewards = torch.as_tensor(rewards[: acts.shape[0]])
            yield make_trajectory(frames_t, acts, rewards)


def read_vp2_npz(path: str | os.PathLike, *, image_size: int | Sequence[int] | None = 64,
                 resize: str = "auto", image_key: str | None = None, action_key: str | None = None) -> Iterator[TensorDict]:
    """The trajectory of one VP² ``.npz`` (``image``/``rgb``/``images``/``obs/rgb`` and ``action``/``actions``)."""
    what = where(path)
    images = (image_key,) if image_key is not None else NPZ_IMAGE_KEYS
    acts_k = (action_key,) if action_key is not None else NPZ_ACTION_KEYS
    arrays = load_npz(path, [images, acts_k])
    ik = next(k for k in images if k in arrays)
    ak = next(k for k in acts_k if k in arrays)
    frames = frames_to_tensor(arrays[ik], image_size, resize=resize, what=f"{what}: {ik!r}")
    frames, acts = _pair(frames, actions_to_tensor(arrays[ak], f"{what}: {ak!r}"), what)
    yield make_trajectory(frames, acts)


def read_vp2(path: str | os.PathLike, **opts) -> Iterator[TensorDict]:
    """:func:`read_vp2_hdf5` for ``.hdf5``/``.h5`` files, :func:`read_vp2_npz` for ``.npz``."""
    ext = os.fspath(path).lower().rsplit(".", 1)[-1]
    if ext in ("hdf5", "h5"):
        yield from read_vp2_hdf5(path, **opts)
    elif ext == "npz":
        yield from read_vp2_npz(path, **{k: v for k, v in opts.items() if k in ("image_size", "resize", "image_key", "action_key")})
    else:
        raise FormatError(f"{where(path)}: VP2 files are .hdf5/.h5 or .npz, not .{ext}")

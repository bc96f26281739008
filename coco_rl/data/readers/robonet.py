"""RoboNet HDF5 trajectories (one ``.hdf5`` file per trajectory).

Layout (written by visual_foresight's ``save_hdf5``, read by RoboNet's
``robonet/datasets/util/hdf5_loader.py`` and ``metadata_helper.py``)::

    file_version                         scalar
    env/                                 attrs: n_cams, cam_encoding ("mp4" | "jpg")
        cam{i}_video/frames              mp4 (H.264) file as a 1-D uint8 array
                                         attrs: shape (H, W, 3), T, image_format ("RGB" | "BGR")
        cam{i}_video/frame{t}            or, "jpg" encoding: one JPEG per frame (uint8 array)
                                         attrs: shape, image_format
        state                            [T, sdim] float
        low_bound, high_bound            [1, adim]-ish action bounds (optional)
    policy/actions                       [T - 1, adim] float
    misc/...                             agent data
    metadata                             attrs: robot, action_space, primitives,
                                         camera_configuration, ...

Frames are also accepted as a raw ``[T, H, W, 3]`` uint8 dataset (``env/cam{i}_video`` itself
or its ``frames``) or raw per-frame ``[H, W, 3]`` datasets ``frame{t}``.

Channel order follows RoboNet's loader: an mp4 decodes to the stored array, flipped when
``image_format == "BGR"``; a JPEG was written with ``cv2.imencode`` of an array whose order
``image_format`` names, so with a true-colour RGB decoder (Pillow, used here) it is flipped
when ``image_format == "RGB"``. Raw arrays are flipped when ``image_format == "BGR"``.

Actions (``adim`` varies per robot: 4 for autograsp Sawyer/Franka/..., 5 with a gripper
dimension) are brought to ``action_dim`` (5 by default, as iVideoGPT's RoboNet preprocessing
does): equal -> kept; one short with ``metadata.primitives == "autograsp"`` -> the gripper
action is imputed from the next state's gripper value against the bounds' midpoint
(RoboNet's ``impute_autograsp_action``); otherwise zero-padded or truncated. The trajectory
length is ``min(state_T, img_T, action_T + 1)`` frames, as in RoboNet's loader.
"""

from __future__ import annotations

import io
import os
import re
from typing import Iterator, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from ..trajectories import make_trajectory
from ._common import FormatError, actions_to_tensor, decode_image, frames_to_tensor, open_hdf5, where

__all__ = ["read_robonet_hdf5", "decode_mp4", "fit_actions"]


def _h5py():
    try:
        import h5py
    except ImportError as e:
        raise ImportError("reading RoboNet files needs h5py (pip install 'coco_rl[robonet]')") from e
    return h5py


def _str(v) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.shape == ():
        return _str(v.item())
    return str(v)


def decode_mp4(blob: bytes, what: str = "mp4") -> np.ndarray:
    """All frames of an encoded video (any container/codec FFmpeg reads) -> ``[T, H, W, 3]`` uint8."""
    try:
        import av
    except ImportError as e:
        raise ImportError(f"{what}: decoding mp4 frames needs PyAV (pip install 'coco_rl[robonet]')") from e
    try:
        with av.open(io.BytesIO(blob), format=None) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    except Exception as e:  # noqa: BLE001 - any decoder failure is a malformed file here
        raise FormatError(f"{what}: cannot decode the video ({type(e).__name__}: {e})") from e
    if not frames:
        raise FormatError(f"{what}: the video holds no frames")
    return np.stack(frames)


def _frame_index(name: str) -> int | None:
    m = re.fullmatch(r"frame(\d+)", name)
    return int(m.group(1)) if m else None


def _read_camera(f, camera: int, path) -> np.ndarray:
    """``[T, H, W, 3]`` uint8 RGB frames of ``env/cam{camera}_video``."""
    h5py = _h5py()
    name = f"env/cam{camera}_video"
    what = f"{where(path)}: {name!r}"
    if name not in f:
        cams = sorted(k for k in f.get("env", {}).keys() if re.fullmatch(r"cam\d+_video", k)) if "env" in f else []
        raise FormatError(f"{where(path)}: no {name!r} (cameras present: {cams or 'none'})")
    node = f[name]
    encoding = _str(f["env"].attrs.get("cam_encoding", "")).lower()

    def fmt(ds, default: str) -> str:
        return _str(ds.attrs.get("image_format", default)).upper()

    def blob(data) -> bytes:
        return data.tobytes() if hasattr(data, "tobytes") else bytes(data)

    if isinstance(node, h5py.Dataset):  # raw [T, H, W, 3]
        arr = node[()]
        return arr[..., ::-1] if fmt(node, "RGB") == "BGR" else arr
    if "frames" in node:
        ds = node["frames"]
        what = f"{where(path)}: '{name}/frames'"
        if ds.ndim == 4:  # raw [T, H, W, 3]
            arr = ds[()]
            return arr[..., ::-1] if fmt(ds, "RGB") == "BGR" else arr
        if ds.ndim > 1:
            raise FormatError(f"{what}: expected an encoded video (1-D uint8 bytes) or raw frames [T, H, W, 3], "
                              f"got shape {ds.shape}")
        frames = decode_mp4(blob(ds[()]), what)
        if fmt(ds, "RGB") == "BGR":
            frames = frames[..., ::-1]
        t = ds.attrs.get("T")
        if t is not None and int(np.asarray(t).reshape(-1)[0]) != frames.shape[0]:
            raise FormatError(f"{what}: attribute T = {int(np.asarray(t).reshape(-1)[0])} but the video decodes "
                              f"to {frames.shape[0]} frames")
        return frames
    indexed = sorted((i, k) for k in node.keys() if (i := _frame_index(k)) is not None)
    if not indexed:
        raise FormatError(f"{what}: neither a 'frames' dataset nor 'frame{{t}}' datasets (has {sorted(node.keys())[:8]})")
    if [i for i, _ in indexed] != list(range(len(indexed))):
        raise FormatError(f"{what}: frame datasets are not numbered 0 .. {len(indexed) - 1}")
    images = []
    for _, k in indexed:
        ds = node[k]
        arr = ds[()]
        if isinstance(arr, np.ndarray) and arr.ndim == 3:  # raw frame
            images.append(arr[..., ::-1] if fmt(ds, "RGB") == "BGR" else arr)
            continue
        img = decode_image(blob(arr), f"{where(path)}: '{name}/{k}'")
        images.append(img[..., ::-1] if fmt(ds, "BGR") == "RGB" else img)  # see the module docstring
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise FormatError(f"{what}: frames of different shapes {sorted(shapes)}")
    return np.stack(images)


def _bound(f, name: str) -> np.ndarray | None:
    """``low_bound`` / ``high_bound`` from the metadata attrs, else ``env/<name>[0]``."""
    if "metadata" in f and name in f["metadata"].attrs:
        return np.asarray(f["metadata"].attrs[name], dtype=np.float64).reshape(-1)
    if "env" in f and name in f["env"]:
        arr = np.asarray(f["env"][name][()], dtype=np.float64)
        return (arr if arr.ndim <= 1 else arr[0]).reshape(-1)
    return None


def fit_actions(actions: np.ndarray, action_dim: int | None, *, primitives: str = "", next_gripper=None,
                low=None, high=None, impute_autograsp: bool = True) -> np.ndarray:
    """RoboNet actions ``[T, adim]`` -> ``[T, action_dim]`` (impute autograsp / zero-pad / truncate).

    ``next_gripper`` is the gripper value of the next state (``env/state[1:, -1]``); ``low`` /
    ``high`` the action bounds whose last entries are the gripper's.
    """
    adim = actions.shape[1]
    if action_dim is None or adim == action_dim:
        return actions
    if (adim + 1 == action_dim and impute_autograsp and primitives == "autograsp" and next_gripper is not None
            and low is not None and high is not None):
        hi, lo = float(high[-1]), float(low[-1])
        grip = np.where(np.asarray(next_gripper)[: actions.shape[0]] > (hi + lo) / 2.0, hi, lo)
        return np.concatenate([actions, grip[:, None].astype(actions.dtype)], axis=1)
    if adim < action_dim:
        return np.concatenate([actions, np.zeros((actions.shape[0], action_dim - adim), actions.dtype)], axis=1)
    return actions[:, :action_dim]


def read_robonet_hdf5(path: str | os.PathLike, *, camera: int = 0, image_size: int | Sequence[int] | None = 64,
                      resize: str = "auto", action_dim: int | None = 5, impute_autograsp: bool = True,
                      with_state: bool = True, state_dim: int | None = 5) -> Iterator[TensorDict]:
    """The trajectory of one RoboNet ``.hdf5`` file.

    Args:
        path: the file.
        camera: which ``env/cam{i}_video`` to read.
        image_size: target frame size (RoboNet's native frames are 240×320 or 48×64);
            ``None`` keeps the native size. An int gives square frames; pass ``(48, 64)`` to keep
            the aspect ratio.
        resize: see :func:`~coco_rl.data.readers._common.frames_to_tensor`.
        action_dim: bring actions to this size (see the module docstring); ``None`` keeps them.
        impute_autograsp: impute the gripper action of autograsp trajectories (RoboNet's default).
        with_state: keep ``env/state`` as ``"state"`` / ``("next", "state")``.
        state_dim: zero-pad or truncate states to this size (RoboNet's ``sdim`` varies per robot;
            its loader's ``target_sdim`` is 5); ``None`` keeps them (a dataset then needs one size).

    Yields:
        one trajectory.

    Raises:
        FormatError: missing groups/datasets, undecodable frames, too few frames.
    """
    h5py = _h5py()
    what = where(path)
    with open_hdf5(h5py, path, what) as f:
        if "policy/actions" not in f:
            raise FormatError(f"{what}: missing dataset 'policy/actions' (top level has {sorted(f.keys())})")
        actions = np.asarray(f["policy/actions"][()])
        if actions.ndim != 2:
            raise FormatError(f"{what}: 'policy/actions' must be [T, adim], got shape {actions.shape}")
        state = np.asarray(f["env/state"][()]) if "env/state" in f else None
        if state is not None and state.ndim == 1:
            state = state[:, None]
        frames = _read_camera(f, camera, path)
        meta = dict(f["metadata"].attrs) if "metadata" in f else {}
        primitives = _str(meta.get("primitives", ""))
        low, high = _bound(f, "low_bound"), _bound(f, "high_bound")
    n = min(frames.shape[0], actions.shape[0] + 1, *(() if state is None else (state.shape[0],)))
    if n < 2:
        raise FormatError(f"{what}: {n} usable frame(s) (frames {frames.shape[0]}, actions {actions.shape[0]}"
                          f"{'' if state is None else f', states {state.shape[0]}'}); need at least 2")
    next_gripper = state[1:, -1] if state is not None else None
    actions = fit_actions(actions.astype(np.float32), action_dim, primitives=primitives, next_gripper=next_gripper,
                          low=low, high=high, impute_autograsp=impute_autograsp)
    frames_t = frames_to_tensor(frames[:n], image_size, resize=resize, what=f"{what}: camera {camera}")
    acts = actions_to_tensor(actions[: n - 1], f"{what}: 'policy/actions'")
    extra = None
    if with_state and state is not None:
        st = state[:n].astype(np.float32)
        if state_dim is not None and st.shape[1] != state_dim:
            st = fit_actions(st, state_dim, impute_autograsp=False)
        st = torch.as_tensor(st)
        extra = {"state": st[:-1], "next.state": st[1:]}
    yield make_trajectory(frames_t, acts, extra=extra)

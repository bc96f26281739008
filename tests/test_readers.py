"""Readers for downloaded datasets, tested on small files written in the real formats."""

import gzip
import io
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from coco_rl.data.readers import FORMATS, FormatError, expand_inputs, read_trajectories
from coco_rl.data.readers import tfrecord as tfr
from coco_rl.data.readers.bair import read_bair_npz, read_bair_tfrecord
from coco_rl.data.readers.convert import _Splitter, convert, main, split_of_path
from coco_rl.data.trajectories import TrajectoryDataset

REPO = Path(__file__).resolve().parents[1]

try:
    import h5py
except ImportError:  # the robonet / vp2 extras
    h5py = None
try:
    import av
except ImportError:
    av = None
needs_h5py = pytest.mark.skipif(h5py is None, reason="needs h5py (pip install 'coco_rl[robonet]')")
needs_av = pytest.mark.skipif(h5py is None or av is None, reason="needs h5py and av (pip install 'coco_rl[robonet]')")


# ----------------------------------------------------------------------------- helpers

def _bitwise_crc32c(data: bytes) -> int:
    """Independent bit-by-bit CRC-32C (slow; small inputs only)."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _mask(c: int) -> int:
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) % (1 << 32)


def _smooth_video(t, h, w, seed=0):
    """Smooth, moving colour gradients (compress well, decode close to the original)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    phase = rng.uniform(0, 2 * np.pi, 3)
    frames = []
    for k in range(t):
        chans = [0.5 + 0.35 * np.sin(2 * np.pi * (xx * (c + 1) * 0.5 + yy * 0.4) + phase[c] + 0.15 * k) for c in range(3)]
        frames.append(np.stack(chans, -1))
    return (np.stack(frames) * 255).round().astype(np.uint8)


def _bair_record(t_steps=30, seed=0, size=64):
    rng = np.random.default_rng(seed)
    aux = rng.integers(0, 256, (t_steps, size, size, 3), dtype=np.uint8)
    main_cam = rng.integers(0, 256, (t_steps, size, size, 3), dtype=np.uint8)
    act = rng.normal(size=(t_steps, 4)).astype(np.float32)
    eef = rng.normal(size=(t_steps, 3)).astype(np.float32)
    feats = {}
    for t in range(t_steps):
        feats[f"{t}/action"] = act[t]
        feats[f"{t}/endeffector_pos"] = eef[t]
        feats[f"{t}/image_aux1/encoded"] = aux[t].tobytes()
        feats[f"{t}/image_main/encoded"] = main_cam[t].tobytes()
    return feats, aux, main_cam, act, eef


def _write_bair(path, n=2, seed=0, t_steps=30):
    recs = [_bair_record(t_steps, seed + i) for i in range(n)]
    tfr.write_tfrecord(path, [r[0] for r in recs])
    return recs


def _frames(traj):
    return torch.cat([traj["pixels"], traj["next", "pixels"][-1:]], 0)


def _hwc(frames):
    return torch.as_tensor(frames).permute(0, 3, 1, 2)


# ----------------------------------------------------------------------------- TFRecord

def test_crc32c_vectors():
    # RFC 3720 B.4 test vectors and the classic check value
    assert tfr.crc32c(b"123456789") == 0xE3069283
    assert tfr.crc32c(bytes(32)) == 0x8A9136AA
    assert tfr.crc32c(b"\xff" * 32) == 0x62A8AB43
    assert tfr.crc32c(bytes(range(32))) == 0x46DD794E
    assert tfr.crc32c(bytes(range(31, -1, -1))) == 0x113FDB5C
    rng = np.random.default_rng(0)
    for n in (0, 1, 17, 5000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert tfr.crc32c(data) == _bitwise_crc32c(data)
        assert tfr.crc32c(memoryview(bytearray(data))) == _bitwise_crc32c(data)  # the reader hands views


def test_crc32c_without_the_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "crc32c", None)  # what an environment without it sees
    tfr._crc32c_package.cache_clear()
    try:
        with pytest.raises(ImportError, match="pip install crc32c"):
            tfr.crc32c(b"x")
    finally:
        tfr._crc32c_package.cache_clear()  # the next call imports the real package again


def test_tfrecord_framing_is_byte_exact(tmp_path):
    recs = [b"", b"hello", bytes(range(256)) * 3]
    path = tmp_path / "x.tfrecord"
    assert tfr.write_tfrecord(path, recs) == 3
    expected = b""
    for r in recs:
        length = struct.pack("<Q", len(r))
        expected += length + struct.pack("<I", _mask(_bitwise_crc32c(length))) + r
        expected += struct.pack("<I", _mask(_bitwise_crc32c(r)))
    assert path.read_bytes() == expected
    assert list(tfr.iter_records(path)) == recs
    gz = tmp_path / "x.tfrecord.gz"
    gz.write_bytes(gzip.compress(expected))  # TFRecordOptions(compression_type="GZIP")
    assert list(tfr.iter_records(gz)) == recs


def test_tfrecord_corruption_and_truncation(tmp_path):
    path = tmp_path / "bad.tfrecords"
    recs = [b"a" * 100, b"b" * 100, b"c" * 100]
    tfr.write_tfrecord(path, recs)
    raw = bytearray(path.read_bytes())
    rec_len = 8 + 4 + 100 + 4
    data_corrupt = bytearray(raw)
    data_corrupt[rec_len + 12 + 50] ^= 0x01  # a data byte of record 1
    p1 = tmp_path / "data_corrupt.tfrecords"
    p1.write_bytes(bytes(data_corrupt))
    it = tfr.iter_records(p1)
    assert next(it) == recs[0]
    with pytest.raises(FormatError, match=r"data_corrupt\.tfrecords, record 1: data CRC mismatch"):
        next(it)
    assert len(list(tfr.iter_records(p1, verify=False))) == 3
    len_corrupt = bytearray(raw)
    len_corrupt[2 * rec_len] ^= 0x04  # the length field of record 2
    p2 = tmp_path / "len_corrupt.tfrecords"
    p2.write_bytes(bytes(len_corrupt))
    with pytest.raises(FormatError, match=r"len_corrupt\.tfrecords, record 2: length CRC mismatch"):
        list(tfr.iter_records(p2))
    for cut, what in ((rec_len + 60, "only 48 remain"), (rec_len + 5, "5 bytes of a 12-byte record header")):
        p3 = tmp_path / f"trunc{cut}.tfrecords"
        p3.write_bytes(bytes(raw[:cut]))
        with pytest.raises(FormatError, match=rf"trunc{cut}\.tfrecords, record 1: truncated file: .*{what}"):
            list(tfr.iter_records(p3))


def test_example_roundtrip_packed_unpacked_and_sequence_example(tmp_path):
    feats = {"img": b"\x00\x01\xff", "many": [b"a", b"bc"], "f": np.array([1.5, -2.25, 1e-3], np.float32),
             "i": [-1, 0, 2 ** 40, -(2 ** 63)], "s": "txt", "empty_f": np.zeros(0, np.float32)}
    for packed in (True, False):
        ex = tfr.parse_example(tfr.encode_example(feats, packed=packed))
        assert ex["img"] == [b"\x00\x01\xff"] and ex["many"] == [b"a", b"bc"] and ex["s"] == [b"txt"]
        assert ex["f"].dtype == np.float32 and ex["f"].tolist() == feats["f"].tolist()
        assert ex["i"].dtype == np.int64 and ex["i"].tolist() == feats["i"]
        assert ex["empty_f"].size == 0
    # a SequenceExample: context (field 1) + feature_lists (field 2), read through its context
    ctx = tfr.encode_example({"a": [3]})
    fl = tfr._len_delim(1, tfr._len_delim(1, b"k") + tfr._len_delim(2, tfr._len_delim(1, tfr._encode_feature([1.0], True))))
    seq = ctx + tfr._len_delim(2, fl)
    assert tfr.parse_example(seq)["a"].tolist() == [3]
    # a malformed proto in a well-framed file
    path = tmp_path / "junk.tfrecord"
    tfr.write_tfrecord(path, [tfr.encode_example({"a": [1]}), b"\x0a\xff\x01\x02"])
    with pytest.raises(FormatError, match=r"junk\.tfrecord, record 1: not a valid tf.train.Example"):
        list(tfr.read_examples(path))


# ----------------------------------------------------------------------------- BAIR

def test_bair_tfrecord(tmp_path):
    path = tmp_path / "traj_0_to_1.tfrecords"
    recs = _write_bair(path, n=2)
    trajs = list(read_bair_tfrecord(path))
    assert len(trajs) == 2
    for traj, (_, aux, _, act, eef) in zip(trajs, recs):
        assert traj.batch_size == torch.Size([29])
        assert torch.equal(_frames(traj), _hwc(aux))  # 30 frames at 64x64, unchanged
        assert traj["action"].dtype == torch.float32
        assert torch.equal(traj["action"], torch.as_tensor(act[:29]))  # the last action is dropped
        assert torch.equal(traj["state"], torch.as_tensor(eef[:29]))
        assert torch.equal(traj["next", "state"], torch.as_tensor(eef[1:]))
        assert traj["next", "truncated"][-1].item() and not traj["next", "terminated"].any()
    main_cam = next(read_bair_tfrecord(path, camera="main", with_state=False))
    assert torch.equal(_frames(main_cam), _hwc(recs[0][2])) and "state" not in main_cam.keys()
    small = next(read_bair_tfrecord(path, image_size=32))
    assert small["pixels"].shape == (29, 3, 32, 32)
    blocks = recs[0][1].astype(np.float64).reshape(30, 32, 2, 32, 2, 3).mean((2, 4))  # area = 2x2 box mean
    assert np.abs(_frames(small).permute(0, 2, 3, 1).numpy() - blocks).max() <= 0.5 + 1e-6
    with pytest.raises(ValueError, match="camera must be one of"):
        next(read_bair_tfrecord(path, camera="side"))


def test_bair_tfrecord_malformed_records(tmp_path):
    good, *_ = _bair_record(seed=1)
    no_image = dict(good)
    del no_image["3/image_aux1/encoded"]
    bad_size = dict(good)
    bad_size["4/image_aux1/encoded"] = b"\x00" * 1000
    path = tmp_path / "traj_1_to_3.tfrecords"
    tfr.write_tfrecord(path, [good, no_image, bad_size])
    it = read_bair_tfrecord(path)
    next(it)
    with pytest.raises(FormatError, match=r"traj_1_to_3\.tfrecords, record 1: missing feature '3/image_aux1/encoded'"):
        next(it)
    tfr.write_tfrecord(path, [good, good, bad_size])
    with pytest.raises(FormatError, match=r"record 2: '4/image_aux1/encoded': 1000 bytes is neither"):
        list(read_bair_tfrecord(path))
    other = tmp_path / "other.tfrecords"
    tfr.write_tfrecord(other, [{"image/encoded": b"x", "label": [1]}])
    with pytest.raises(FormatError, match=r"other\.tfrecords, record 0: no '\{t\}/action' features"):
        list(read_bair_tfrecord(other))


def test_bair_npz(tmp_path):
    _, aux, main_cam, act, _ = _bair_record(seed=3)
    path = tmp_path / "traj_00000.npz"
    # iVideoGPT's preprocess_bair.py saves int64 images (np.array(img.getdata())) and float64 actions
    np.savez_compressed(path, image=main_cam.astype(np.int64), aux1_image=aux.astype(np.int64),
                        action=act.astype(np.float64))
    (traj,) = read_bair_npz(path)
    assert torch.equal(_frames(traj), _hwc(aux)) and torch.allclose(traj["action"], torch.as_tensor(act[:29]))
    (traj,) = read_bair_npz(path, camera="main")
    assert torch.equal(_frames(traj), _hwc(main_cam))
    bad = tmp_path / "bad.npz"
    np.savez(bad, image=main_cam, action=act)
    with pytest.raises(FormatError, match=r"bad\.npz: missing array 'aux1_image'; the file has \['action', 'image'\]"):
        list(read_bair_npz(bad))
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, aux1_image=np.array([{"a": 1}], dtype=object), action=act)
    with pytest.raises(FormatError, match=r"pickled\.npz: holds object arrays"):
        list(read_bair_npz(pickled))
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, aux1_image=aux, action=act[:10])
    with pytest.raises(FormatError, match="30 frames and 10 actions"):
        list(read_bair_npz(wrong))
    notzip = tmp_path / "notzip.npz"
    notzip.write_bytes(b"garbage")
    with pytest.raises(FormatError, match=r"notzip\.npz"):
        list(read_bair_npz(notzip))


# ----------------------------------------------------------------------------- RoboNet

def _encode_mp4(frames):
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4") as out:
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        stream = out.add_stream(codec, rate=10)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        if codec == "libx264":
            stream.options = {"crf": "18"}
        else:
            stream.bit_rate = 4_000_000
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


def _robonet_file(path, frames, actions, *, encoding="mp4", state=None, primitives="none", bounds=None,
                  image_format="RGB", layout=None):
    """A RoboNet hdf5 as visual_foresight's save_hdf5 writes it."""
    t = frames.shape[0]
    state = np.random.default_rng(0).normal(size=(t, 5)) if state is None else state
    with h5py.File(path, "w") as f:
        f["file_version"] = "0.1.0"
        env = f.create_group("env")
        env.attrs["n_cams"] = 1
        env.attrs["cam_encoding"] = "jpg" if encoding == "jpg" else "mp4"
        env["state"] = state
        if bounds is not None:
            env["low_bound"], env["high_bound"] = bounds[0][None], bounds[1][None]
        if layout == "dataset":
            env["cam0_video"] = frames
        else:
            cam = env.create_group("cam0_video")
            if encoding == "mp4":
                ds = cam.create_dataset("frames", data=_encode_mp4(frames))
                ds.attrs["shape"], ds.attrs["T"], ds.attrs["image_format"] = frames[0].shape, t, image_format
            elif encoding == "raw":
                cam.create_dataset("frames", data=frames)
            else:  # jpg: one encoded image per frame
                from PIL import Image

                for k, img in enumerate(frames):
                    b = io.BytesIO()
                    Image.fromarray(img).save(b, format="JPEG", quality=95)
                    ds = cam.create_dataset(f"frame{k}", data=np.frombuffer(b.getvalue(), np.uint8))
                    ds.attrs["shape"], ds.attrs["image_format"] = img.shape, image_format
        f.create_group("policy")["actions"] = actions
        f.create_group("misc")
        meta = f.create_group("metadata")
        meta.attrs["robot"], meta.attrs["primitives"], meta.attrs["action_space"] = "sawyer", primitives, "x,y,z,theta"
        meta.attrs["camera_configuration"] = "fixed"
    return path


@needs_av
def test_robonet_mp4_blob(tmp_path):
    from coco_rl.data.readers.robonet import read_robonet_hdf5

    frames = _smooth_video(12, 48, 64)
    actions = np.random.default_rng(1).normal(size=(11, 5)).astype(np.float32)
    path = _robonet_file(tmp_path / "sawyer_traj0.hdf5", frames, actions)
    (traj,) = read_robonet_hdf5(path, image_size=None)
    got = _frames(traj).permute(0, 2, 3, 1).numpy().astype(np.float64)
    assert got.shape == frames.shape
    assert np.abs(got - frames).mean() < 6.0  # lossy H.264 on smooth images (~2.6 with crf 18)
    assert torch.equal(traj["action"], torch.as_tensor(actions))
    assert traj["state"].shape == (11, 5)
    (small,) = read_robonet_hdf5(path)  # default 64x64
    assert small["pixels"].shape == (11, 3, 64, 64)
    (sized,) = read_robonet_hdf5(path, image_size=(24, 32))
    ref = torch.nn.functional.interpolate(_hwc(frames).float(), size=(24, 32), mode="area")
    assert (_frames(sized).float() - ref).abs().mean() < 6.0
    bgr = _robonet_file(tmp_path / "bgr.hdf5", frames, actions, image_format="BGR")
    (flipped,) = read_robonet_hdf5(bgr, image_size=None)
    assert torch.equal(_frames(flipped), _frames(traj).flip(1))


@needs_h5py
def test_robonet_raw_and_jpeg_frames(tmp_path):
    from coco_rl.data.readers.robonet import read_robonet_hdf5

    frames = _smooth_video(6, 32, 40, seed=2)
    frames[:, :8, :8] = (255, 0, 0)  # a red corner: catches channel swaps
    actions = np.zeros((5, 5), np.float32)
    for layout in (None, "dataset"):
        p = _robonet_file(tmp_path / f"raw_{layout}.hdf5", frames, actions, encoding="raw", layout=layout)
        (traj,) = read_robonet_hdf5(p, image_size=None)
        assert torch.equal(_frames(traj), _hwc(frames))
    # jpg files hold true-colour JPEGs (cv2.imencode of BGR arrays) tagged image_format="BGR"
    p = _robonet_file(tmp_path / "jpg.hdf5", frames, actions, encoding="jpg", image_format="BGR")
    (traj,) = read_robonet_hdf5(p, image_size=None)
    got = _frames(traj).permute(0, 2, 3, 1).numpy().astype(np.float64)
    assert np.abs(got - frames).mean() < 3.0 and got[0, 2, 2, 0] > 200 and got[0, 2, 2, 2] < 60


@needs_h5py
def test_robonet_actions_to_5d(tmp_path):
    from coco_rl.data.readers.robonet import read_robonet_hdf5

    frames = _smooth_video(5, 16, 16)
    rng = np.random.default_rng(4)
    for adim in (3, 4, 6, 7):
        a = rng.normal(size=(4, adim)).astype(np.float32)
        (traj,) = read_robonet_hdf5(_robonet_file(tmp_path / f"a{adim}.hdf5", frames, a, encoding="raw"))
        assert traj["action"].shape == (4, 5)
        if adim < 5:
            assert torch.equal(traj["action"][:, :adim], torch.as_tensor(a)) and not traj["action"][:, adim:].any()
        else:
            assert torch.equal(traj["action"], torch.as_tensor(a[:, :5]))
        (native,) = read_robonet_hdf5(tmp_path / f"a{adim}.hdf5", action_dim=None)
        assert native["action"].shape == (4, adim)
    # autograsp: 4-D actions + imputed gripper action from the next state's gripper value
    state = np.zeros((5, 5))
    state[:, -1] = [0.0, 0.9, -0.5, 0.8, 0.95]
    a = rng.normal(size=(4, 4)).astype(np.float32)
    bounds = (np.array([-1, -1, -1, -1.0]), np.array([1, 1, 1, 1.0]))
    p = _robonet_file(tmp_path / "autograsp.hdf5", frames, a, encoding="raw", state=state, primitives="autograsp",
                      bounds=bounds)
    (traj,) = read_robonet_hdf5(p)
    assert traj["action"][:, 4].tolist() == [1.0, -1.0, 1.0, 1.0]  # > midpoint 0 -> high bound
    assert torch.equal(traj["action"][:, :4], torch.as_tensor(a))
    # lengths: min(state_T, img_T, action_T + 1)
    (traj,) = read_robonet_hdf5(_robonet_file(tmp_path / "long.hdf5", frames, np.zeros((9, 5)), encoding="raw"))
    assert traj.batch_size == torch.Size([4])


@needs_h5py
def test_robonet_errors(tmp_path):
    from coco_rl.data.readers.robonet import read_robonet_hdf5

    frames = _smooth_video(4, 16, 16)
    p = _robonet_file(tmp_path / "ok.hdf5", frames, np.zeros((3, 5)), encoding="raw")
    with pytest.raises(FormatError, match=r"ok\.hdf5: no 'env/cam1_video' \(cameras present: \['cam0_video'\]\)"):
        list(read_robonet_hdf5(p, camera=1))
    with h5py.File(p, "a") as f:
        del f["policy/actions"]
    with pytest.raises(FormatError, match=r"ok\.hdf5: missing dataset 'policy/actions'"):
        list(read_robonet_hdf5(p))
    notfile = tmp_path / "nope.hdf5"
    notfile.write_bytes(b"not hdf5")
    with pytest.raises(FormatError, match=r"nope\.hdf5: not a readable HDF5 file"):
        list(read_robonet_hdf5(notfile))
    badvid = tmp_path / "badvid.hdf5"
    _robonet_file(badvid, frames, np.zeros((3, 5)), encoding="raw")
    with h5py.File(badvid, "a") as f:
        del f["env/cam0_video/frames"]
        f["env/cam0_video/frames"] = np.frombuffer(b"\x00\x00\x00\x18ftypmp42" + bytes(200), np.uint8)
    if av is None:
        return
    with pytest.raises(FormatError, match=r"badvid\.hdf5: 'env/cam0_video/frames': cannot decode the video"):
        list(read_robonet_hdf5(badvid))


# ----------------------------------------------------------------------------- VP2

def _vp2_file(path, demos, *, cam="agentview_shift_2_image", next_obs=True, masks=None, size=24):
    rng = np.random.default_rng(5)
    out = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "robosuite"})
        for name, t in demos.items():
            frames = rng.integers(0, 256, (t + 1, size, size, 3), dtype=np.uint8)
            acts = rng.uniform(-1, 1, (t, 4)).astype(np.float32)
            rew = rng.normal(size=t).astype(np.float32)
            g = data.create_group(name)
            g["actions"], g["rewards"], g["dones"] = acts, rew, np.zeros(t)
            g.create_group("obs")[cam] = frames[:-1]
            g["obs"]["robot0_eef_pos"] = np.zeros((t, 3))
            if next_obs:
                g.create_group("next_obs")[cam] = frames[1:]
            out[name] = (frames, acts, rew)
        data.attrs["total"] = sum(demos.values())
        for k, names in (masks or {}).items():
            f[f"mask/{k}"] = np.array(names, dtype="S")
    return out


@needs_h5py
def test_vp2_hdf5(tmp_path):
    from coco_rl.data.readers.vp2 import read_vp2_hdf5

    p = tmp_path / "robosuite_demo.hdf5"
    ref = _vp2_file(p, {"demo_1": 5, "demo_10": 4, "demo_2": 6}, masks={"train": ["demo_1", "demo_10"], "valid": ["demo_2"]})
    trajs = list(read_vp2_hdf5(p, image_size=None))
    assert [t.batch_size[0] for t in trajs] == [5, 6, 4]  # demo_1, demo_2, demo_10
    for traj, name in zip(trajs, ["demo_1", "demo_2", "demo_10"]):
        frames, acts, rew = ref[name]
        assert torch.equal(_frames(traj), _hwc(frames))  # obs + the last next_obs frame
        assert torch.equal(traj["action"], torch.as_tensor(acts))
        assert torch.equal(traj["next", "reward"].squeeze(-1), torch.as_tensor(rew))
    assert [t.batch_size[0] for t in read_vp2_hdf5(p, mask="valid")] == [6]
    assert [t.batch_size[0] for t in read_vp2_hdf5(p, mask="train")] == [5, 4]
    assert next(read_vp2_hdf5(p))["pixels"].shape == (5, 3, 64, 64)
    with pytest.raises(FormatError, match=r"robosuite_demo\.hdf5: no 'mask/test' \(masks: \['train', 'valid'\]\)"):
        list(read_vp2_hdf5(p, mask="test"))
    q = tmp_path / "robodesk.hdf5"
    ref = _vp2_file(q, {"demo_0": 5}, cam="camera_image", next_obs=False)
    (traj,) = read_vp2_hdf5(q, image_size=None)
    assert traj.batch_size == torch.Size([4])  # no next_obs: the last action is dropped
    assert torch.equal(_frames(traj), _hwc(ref["demo_0"][0][:-1]))
    with pytest.raises(FormatError, match=r"robodesk\.hdf5, demo 'demo_0': no obs 'side'"):
        list(read_vp2_hdf5(q, camera="side"))


def test_vp2_npz_and_dispatch(tmp_path):
    frames = np.random.default_rng(6).integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
    acts = np.random.default_rng(7).uniform(-1, 1, (8, 5)).astype(np.float32)
    np.savez_compressed(tmp_path / "train_eps_00001.npz", image=frames, action=acts)  # iVideoGPT preprocess_vp2.py
    np.savez(tmp_path / "b.npz", rgb=frames, actions=acts[:7])
    trajs = list(read_trajectories("vp2", tmp_path, image_size=32))
    assert len(trajs) == 2 and all(t.batch_size == torch.Size([7]) for t in trajs)
    assert all(torch.equal(_frames(t), _hwc(frames)) for t in trajs)
    np.savez(tmp_path / "c.npz", video=frames, actions=acts)
    with pytest.raises(FormatError, match=r"c\.npz: missing array one of \['image', 'rgb', 'images', 'obs/rgb'\]"):
        list(read_trajectories("vp2", tmp_path / "c.npz"))


# ----------------------------------------------------------------------------- API and converter

def test_read_trajectories_api(tmp_path):
    for split in ("train", "test"):
        (tmp_path / split).mkdir()
        _write_bair(tmp_path / split / "traj_0_to_1.tfrecords", n=1, seed=len(split))
    assert len(expand_inputs("bair", tmp_path)) == 2
    assert len(expand_inputs("bair", str(tmp_path / "**" / "*.tfrecords"))) == 2
    assert [p.parent.name for p in expand_inputs("bair", [tmp_path / "train"])] == ["train"]
    trajs = list(read_trajectories("bair", tmp_path, image_size=16, camera="main"))
    assert len(trajs) == 2 and trajs[0]["pixels"].shape == (29, 3, 16, 16)
    with pytest.raises(TypeError, match=r"takes no option\(s\) \['action_dim'\]"):
        read_trajectories("bair", tmp_path, action_dim=5)
    with pytest.raises(FileNotFoundError):
        read_trajectories("bair", tmp_path / "missing")
    with pytest.raises(ValueError, match="unknown format"):
        read_trajectories("kinetics", tmp_path)
    assert split_of_path("a/softmotion30_44k/test/traj_0_to_255.tfrecords") == "test"
    assert split_of_path("/data/test/bair/train/x.npz") == "train" and split_of_path("x.npz") is None
    assert set(FORMATS) == {"bair", "bair-npz", "robonet", "vp2"}


def test_random_split_is_exact_and_deterministic():
    for f, n in ((0.1, 100), (0.25, 9), (0.5, 7)):
        s = _Splitter(f, seed=3)
        picks = [k for k in range(n) if s.is_test(k)]
        assert abs(len(picks) - n * f) <= 1 and picks == [k for k in range(n) if _Splitter(f, 3).is_test(k)]


def test_convert_bair_path_split(tmp_path):
    src = tmp_path / "softmotion30_44k"
    recs = {}
    for split, n in (("train", 3), ("test", 1)):
        (src / split).mkdir(parents=True)
        recs[split] = _write_bair(src / split / "traj_0_to_3.tfrecords", n=n, seed=10 * n)
    out = tmp_path / "data" / "bair"
    assert main(["convert", "--format", "bair", "--input", str(src), "--out", str(out), "--no-progress"]) == 0
    train, test = TrajectoryDataset(out, "train"), TrajectoryDataset(out, "test")
    assert (train.n_episodes, test.n_episodes, len(train), train.action_dim) == (3, 1, 87, 4)
    assert torch.equal(test.frames(0), _hwc(recs["test"][0][1]))
    assert torch.equal(train.frames(2), _hwc(recs["train"][2][1]))
    meta = train.metadata
    assert meta["source"] == "bair" and meta["info"]["split"] == "path"
    assert meta["info"]["inputs"] == ["test/traj_0_to_3.tfrecords", "train/traj_0_to_3.tfrecords"]
    assert meta["info"]["reader_options"]["image_size"] == 64
    clip = train.replay_buffer(batch_size=2, slice_len=4).sample()
    assert clip["pixels"].shape == (2, 4, 3, 64, 64)
    assert main(["convert", "--format", "bair", "--input", str(src), "--out", str(out), "--no-progress"]) == 1  # exists


def test_convert_random_split_and_skip_errors(tmp_path):
    src = tmp_path / "npz"
    src.mkdir()
    for i in range(10):
        _, aux, main_cam, act, _ = _bair_record(t_steps=6, seed=i, size=16)
        np.savez(src / f"traj_{i:05d}.npz", image=main_cam, aux1_image=aux, action=act)
    (src / "traj_99999.npz").write_bytes(b"broken")
    out = tmp_path / "out"
    with pytest.raises(FormatError, match=r"traj_99999\.npz"):
        convert("bair-npz", src, out, test_fraction=0.2, progress=False, image_size=16)
    assert not out.exists()
    with pytest.warns(UserWarning, match="skipped"):
        convert("bair-npz", src, out, test_fraction=0.2, progress=False, image_size=16, skip_errors=True)
    train, test = TrajectoryDataset(out, "train"), TrajectoryDataset(out, "test")
    assert (train.n_episodes, test.n_episodes) == (8, 2) and len(train) == 8 * 5
    assert [s["file"].endswith("traj_99999.npz") for s in train.metadata["info"]["skipped"]] == [True]
    assert train.metadata["info"]["split"] == "random"


def _split_files(root, split):
    return {q.relative_to(root).as_posix(): q.read_bytes() for q in sorted((Path(root) / split).rglob("*")) if q.is_file()}


def test_convert_val_fraction_takes_val_from_train_and_leaves_test(tmp_path):
    src = tmp_path / "npz"
    src.mkdir()
    for i in range(10):
        _, aux, main_cam, act, _ = _bair_record(t_steps=6, seed=i, size=16)
        np.savez(src / f"traj_{i:05d}.npz", image=main_cam, aux1_image=aux, action=act)
    kw = dict(test_fraction=0.2, progress=False, image_size=16)
    before = convert("bair-npz", src, tmp_path / "before", **kw)
    after = convert("bair-npz", src, tmp_path / "after", val_fraction=0.25, **kw)
    assert _split_files(after, "test") == _split_files(before, "test")  # test: the same bytes
    old = TrajectoryDataset(before, "train")
    train, val = TrajectoryDataset(after, "train"), TrajectoryDataset(after, "val")
    assert (old.n_episodes, train.n_episodes, val.n_episodes) == (8, 6, 2)  # 0.25 of the 8 train-side ones
    old_frames = [old.frames(i) for i in range(old.n_episodes)]
    new_frames = [train.frames(i) for i in range(6)] + [val.frames(i) for i in range(2)]
    for o in old_frames:  # train and val partition the former train split
        assert sum(torch.equal(o, f) for f in new_frames) == 1
    assert val.metadata["info"]["val_fraction"] == 0.25
    none = convert("bair-npz", src, tmp_path / "none", val_fraction=0.0, **kw)
    assert "val" not in TrajectoryDataset(none, "train").metadata["splits"]
    with pytest.raises(ValueError, match="val_fraction must be in"):
        convert("bair-npz", src, tmp_path / "bad", val_fraction=1.0, **kw)


@needs_h5py
def test_convert_vp2_mask_split(tmp_path):
    p = tmp_path / "vp2.hdf5"
    _vp2_file(p, {"demo_1": 3, "demo_2": 4, "demo_3": 5}, masks={"train": ["demo_1", "demo_3"], "valid": ["demo_2"]})
    out = convert("vp2", p, tmp_path / "out", split="mask", progress=False, image_size=16)
    assert TrajectoryDataset(out, "train").n_episodes == 2 and len(TrajectoryDataset(out, "test")) == 4


@needs_av
def test_cli_subprocess(tmp_path):
    src = tmp_path / "robonet"
    src.mkdir()
    for i in range(3):
        _robonet_file(src / f"traj{i}.hdf5", _smooth_video(6, 24, 32, seed=i),
                      np.random.default_rng(i).normal(size=(5, 4)).astype(np.float32))
    out = tmp_path / "data" / "robonet"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "coco_rl.data.readers", "convert", "--format", "robonet", "--input",
           str(src / "*.hdf5"), "--out", str(out), "--test-fraction", "0.34", "--image-size", "32",
           "--opt", "with_state=false"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "wrote" in res.stdout
    train, test = TrajectoryDataset(out, "train"), TrajectoryDataset(out, "test")
    assert (train.n_episodes, test.n_episodes, train.action_dim) == (2, 1, 5)
    assert train.data["pixels"].shape[1:] == (3, 32, 32) and "state" not in train.data.keys()
    assert train.metadata["info"]["reader_options"] == {"image_size": 32, "resize": "auto", "with_state": False}

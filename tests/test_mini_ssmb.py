import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import coco_rl.data.mini_ssmb as mini_ssmb_module
from coco_rl.data import DatasetError, MiniSSMB, make_mini_ssmb
from coco_rl.data.mini_ssmb import add_val, main
from coco_rl.envs.minigrid import MiniGridState, forward_blocked, next_state, render_state


def files_of(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def test_layout_and_contract(ssmb_train):
    d = ssmb_train.data
    n = len(ssmb_train)
    assert n == 800
    assert d["pixels"].shape == (n, 3, 64, 64) and d["pixels"].dtype == torch.uint8
    assert d["action"].shape == (n, 4) and (d["action"].sum(-1) == 1).all()
    assert d["branches", "pixels"].shape == (n, 4, 3, 64, 64)
    for key in ("reward", "done", "terminated", "truncated"):
        assert d["next", key].shape == (n, 1)
    # the factual next frame is the branch of the factual action
    idx = d["action"].argmax(-1)
    assert torch.equal(d["next", "pixels"], d["branches", "pixels"][torch.arange(n), idx])
    # the noop branch is the current frame
    assert torch.equal(d["branches", "pixels"][:, 3], d["pixels"])
    # within an episode the next frame is the following state's frame
    same_ep = d["episode"][1:] == d["episode"][:-1]
    assert torch.equal(d["next", "pixels"][:-1][same_ep], d["pixels"][1:][same_ep])
    # every episode ends with done, and only there
    ends = torch.cat([~same_ep, torch.tensor([True])])
    assert torch.equal(d["next", "done"].squeeze(-1), ends)


def test_branches_match_stored_states(ssmb_test):
    d = ssmb_test.data
    for i in range(0, len(ssmb_test), 7):
        s = MiniGridState(d["state", "layout"][i].numpy(), tuple(d["state", "agent_pos"][i].tolist()), int(d["state", "agent_dir"][i]))
        assert np.array_equal(render_state(s).transpose(2, 0, 1), d["pixels"][i].numpy())
        assert bool(d["blocked"][i]) == forward_blocked(s)
        for a in range(4):
            assert np.array_equal(render_state(next_state(s, a)).transpose(2, 0, 1), d["branches", "pixels"][i, a].numpy())


def test_default_policy_bias_in_metadata(ssmb_train):
    stats = ssmb_train.stats
    assert stats["action_counts"]["noop"] == 0  # the zero action is never observed
    assert stats["rule_agreement"] > 0.85  # the action is predictable from the frame
    assert 0.8 < stats["rule_decided_fraction"] < 0.97
    assert 0 < stats["blocked_forward_fraction"] < 1
    acts = ssmb_train.data["action"].argmax(-1)
    blocked = ssmb_train.data["blocked"]
    # forward when free, turn when blocked (up to epsilon)
    assert (acts[~blocked] == 2).double().mean() > 0.85
    assert (acts[blocked] != 2).double().mean() > 0.9


def test_splits_disjoint(ssmb_root, ssmb_train, ssmb_test, ssmb_val):
    meta = json.loads((ssmb_root / "metadata.json").read_text())
    tr, te, va = (meta["splits"][s]["episode_seeds"] for s in ("train", "test", "val"))
    assert tr[0] % 2 == 0 and te[0] % 2 == 1  # parity separates seeds
    assert max(tr + te) < 10**12 <= min(va)  # val seeds above every train / test one
    def layouts(ds):
        return {bytes(x.numpy().tobytes()) for x in ds.data["state", "layout"]}
    assert not layouts(ssmb_train) & layouts(ssmb_test)
    assert not layouts(ssmb_val) & (layouts(ssmb_train) | layouts(ssmb_test))
    assert len(ssmb_val) == 200 and ssmb_val.stats["n_states"] == 200


def _split_digest(root, split):
    """SHA-256 over (relative path, SHA-256 of the bytes) of every file of one split, in path order."""
    h = hashlib.sha256()
    for p in sorted((Path(root) / split).rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def test_val_leaves_the_train_and_test_bytes_as_they_were(tmp_path):
    # digests of make_mini_ssmb(root, 120, 40, seed=3) computed with the library at commit 2cef7c7,
    # before Mini-SSMB had a val split (the same function as _split_digest, run on that checkout)
    root = make_mini_ssmb(tmp_path / "d", 120, 40, seed=3, progress=False)
    assert _split_digest(root, "train") == "1f0fabe2f3509fd02e461df5fd2055798a72f91ac0ecfcb75b2beee3aaf969ba"
    assert _split_digest(root, "test") == "b2228dbbf1e998294a36b470b3e6a9b3cae646361ab8bfe60db563e37a1f08cc"
    assert len(MiniSSMB(root, "val")) == 40  # n_val defaults to n_test
    bigger = make_mini_ssmb(tmp_path / "e", 120, 40, seed=3, n_val=90, progress=False)
    for split in ("train", "test"):
        assert _split_digest(bigger, split) == _split_digest(root, split)


def test_a_dataset_without_val_loads_and_gets_the_val_a_fresh_one_has(tmp_path):
    fresh = make_mini_ssmb(tmp_path / "fresh", 120, 40, seed=3, n_val=30, progress=False)
    root = make_mini_ssmb(tmp_path / "old", 120, 40, seed=3, n_val=0, progress=False)
    assert not (root / "val").exists()
    # as a dataset written before val splits existed: no n_val among the generator parameters
    meta_path = root / "metadata.json"
    meta = json.loads(meta_path.read_text())
    del meta["generator"]["n_val"]
    meta_path.write_text(json.dumps(meta))
    assert len(MiniSSMB(root, "train")) == 120 and len(MiniSSMB(root, "test")) == 40
    with pytest.raises(DatasetError, match=r"has no val split .*--add-val"):
        MiniSSMB(root, "val")
    with pytest.raises(FileExistsError, match="generated with"):  # other parameters still refuse
        make_mini_ssmb(root, 120, 41, seed=3, exist_ok=True, progress=False)
    assert make_mini_ssmb(root, 120, 40, seed=3, n_val=30, exist_ok=True, progress=False) == root  # adds it
    assert files_of(root) == files_of(fresh)  # every byte, metadata.json included
    with pytest.raises(FileExistsError, match="already has a val split"):
        add_val(root)


def test_add_val_command(tmp_path, capsys):
    root = make_mini_ssmb(tmp_path / "d", 60, 20, n_val=0, progress=False)
    before = files_of(root)
    main(["--root", str(root), "--add-val", "--n-val", "25", "--quiet"])
    assert "val: 25 states" in capsys.readouterr().out
    after = files_of(root)
    assert all(after[k] == v for k, v in before.items() if k != "metadata.json")
    assert len(MiniSSMB(root, "val")) == 25
    with pytest.raises(ValueError, match=r"seed must be in \[0, 50000\)"):
        make_mini_ssmb(tmp_path / "s", 10, 10, seed=50_000, progress=False)


def test_byte_identical_and_seed_dependent(tmp_path):
    a = make_mini_ssmb(tmp_path / "a", 120, 40, seed=3, progress=False)
    b = make_mini_ssmb(tmp_path / "b", 120, 40, seed=3, progress=False)
    c = make_mini_ssmb(tmp_path / "c", 120, 40, seed=4, progress=False)
    fa, fb = files_of(a), files_of(b)
    assert fa.keys() == fb.keys() and all(fa[k] == fb[k] for k in fa)
    assert files_of(c)["train/pixels.memmap"] != fa["train/pixels.memmap"]


def test_other_policies(tmp_path):
    root = make_mini_ssmb(tmp_path / "u", 300, 50, policy="uniform", progress=False)
    stats = MiniSSMB(root, "train").stats
    assert stats["action_counts"]["noop"] > 30 and stats["rule_decided_fraction"] == 0
    root = make_mini_ssmb(tmp_path / "f", 300, 50, policy="fixed", action_probs=(0, 0, 0, 1), progress=False)
    assert MiniSSMB(root, "train").stats["action_frequencies"]["noop"] == 1.0
    with pytest.raises(ValueError, match="sum"):
        make_mini_ssmb(tmp_path / "g", 10, 10, policy="fixed", action_probs=(1, 1, 0, 0), progress=False)
    with pytest.raises(ValueError, match="unknown behaviour policy"):
        make_mini_ssmb(tmp_path / "h", 10, 10, policy="greedy", progress=False)
    assert not (tmp_path / "g").exists()


def test_exists_overwrite_exist_ok(tmp_path):
    root = make_mini_ssmb(tmp_path / "d", 50, 20, progress=False)
    with pytest.raises(FileExistsError):
        make_mini_ssmb(root, 50, 20, progress=False)
    assert make_mini_ssmb(root, 50, 20, exist_ok=True, progress=False) == root
    with pytest.raises(FileExistsError, match="generated with"):
        make_mini_ssmb(root, 60, 20, exist_ok=True, progress=False)
    make_mini_ssmb(root, 60, 20, overwrite=True, progress=False)
    assert len(MiniSSMB(root, "train")) == 60


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mini_ssmb_module, "_split_stats", boom)
    with pytest.raises(KeyboardInterrupt):
        make_mini_ssmb(tmp_path / "d", 50, 20, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_missing_partial_corrupt_errors(tmp_path):
    with pytest.raises(DatasetError, match="metadata.json not found"):
        MiniSSMB(tmp_path / "nothing")
    (tmp_path / ".nothing.tmp-123").mkdir()
    with pytest.raises(DatasetError, match="interrupted generation"):
        MiniSSMB(tmp_path / "nothing")
    root = make_mini_ssmb(tmp_path / "d", 50, 20, progress=False)
    with pytest.raises(ValueError, match="split must be"):
        MiniSSMB(root, "validation")
    pix = root / "test" / "pixels.memmap"
    data = bytearray(pix.read_bytes())
    data[100] ^= 0xFF
    pix.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="test/pixels.memmap fails its SHA-256"):
        MiniSSMB(root, "test")
    MiniSSMB(root, "train")  # the other split is intact
    pix.write_bytes(bytes(data[:-10]))
    with pytest.raises(DatasetError, match="partial or truncated"):
        MiniSSMB(root, "test", verify=False)
    os.remove(pix)
    with pytest.raises(DatasetError, match="missing"):
        MiniSSMB(root, "test")
    (root / "metadata.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        MiniSSMB(root, "train")
    (root / "metadata.json").write_text(json.dumps({"format": "mini-ssmb", "format_version": 99}))
    with pytest.raises(DatasetError, match="format_version"):
        MiniSSMB(root, "train")


def test_replay_buffer_clips_stay_in_episodes(ssmb_train):
    rb = ssmb_train.replay_buffer(batch_size=16, slice_len=4)
    for _ in range(5):
        clip = rb.sample()
        assert clip.batch_size == (16, 4)
        assert (clip["episode"] == clip["episode"][:, :1]).all()
        assert (clip["step"].diff(dim=1) == 1).all()
        assert torch.equal(clip["next", "pixels"][:, :-1], clip["pixels"][:, 1:])
        assert "branches" not in clip.keys()
    with pytest.raises(ValueError, match="positive"):
        ssmb_train.replay_buffer(batch_size=0)


def test_context_frames(ssmb_train):
    d = ssmb_train.data
    starts = torch.nonzero(d["step"] == 0).squeeze(-1)
    i = int(starts[1])  # first state of an episode: history repeats it
    batch = ssmb_train.branch_batch([i, i + 2], context_frames=3)
    ctx = batch["context", "pixels"]
    assert ctx.shape == (2, 3, 3, 64, 64)
    assert (ctx[0] == d["pixels"][i]).all()
    assert torch.equal(ctx[1], d["pixels"][i : i + 3])
    with pytest.raises(IndexError):
        ssmb_train.branch_batch([len(ssmb_train)])


def test_cli(tmp_path, capsys):
    root = main(["--root", str(tmp_path / "cli"), "--n-train", "60", "--n-test", "20", "--quiet"])
    assert len(MiniSSMB(root, "test")) == 20
    assert "train: 60 states" in capsys.readouterr().out


def test_interrupted_add_val_leaves_the_dataset_as_it_was(tmp_path, monkeypatch):
    root = make_mini_ssmb(tmp_path / "d", 50, 20, n_val=0, progress=False)
    before = files_of(root)

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mini_ssmb_module, "_split_stats", boom)
    with pytest.raises(KeyboardInterrupt):
        add_val(root, 10, progress=False)
    assert files_of(root) == before and sorted(p.name for p in root.iterdir()) == ["metadata.json", "test", "train"]

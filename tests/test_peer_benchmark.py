"""The iVideoGPT peer (benchmarks/peer_ivideogpt.py) and the throughput benchmark's entry points."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from coco_rl.models.transformer import TransformerConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks" / "imagination_throughput.py"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


peer_module = _load("peer_ivideogpt")

V, N, A = 48, 5, 3


def _peer(dtype=torch.float32):
    torch.manual_seed(0)
    # grid_conv=False: the peer reads only the sizes, and N = 5 is not a square grid
    cfg = TransformerConfig.tiny(vocab_size=V, tokens_per_frame=N, action_dim=A, max_frames=4, n_layer=2, n_embd=32,
                                 grid_conv=False)
    return peer_module.IVideoGPTPeer(cfg, A).to(dtype).eval()


def _inputs(b=2, c=1, k=2):
    g = torch.Generator().manual_seed(1)
    ctx = torch.randint(0, V, (b, c, N), generator=g)
    actions = torch.nn.functional.one_hot(torch.randint(0, A, (b, k), generator=g), A)
    return ctx, actions


def test_peer_imagine_shape_range_and_seed():
    peer = _peer()
    ctx, actions = _inputs(b=3, c=1, k=3)
    out = peer.imagine(ctx, actions, top_k=100, temperature=1.0, seed=0)
    assert out.shape == (3, 3, N) and out.dtype == torch.long
    assert int(out.min()) >= 0 and int(out.max()) < V
    state = torch.get_rng_state()
    assert torch.equal(peer.imagine(ctx, actions, seed=0), out)  # seeded: reproducible ...
    assert torch.equal(torch.get_rng_state(), state)  # ... and the global RNG untouched
    with pytest.raises(ValueError, match="max_frames"):
        peer.imagine(ctx, torch.nn.functional.one_hot(torch.zeros(3, 4, dtype=torch.long), A))


def _reference_greedy(peer, ctx, actions):
    """Token by token with the full forward (no cache) on the layout of the brief, argmax."""
    llm = peer.llm
    table = llm.get_input_embeddings().weight
    b, c, n = ctx.shape
    d = table.shape[1]
    pieces = []
    for i in range(c):
        pieces += [peer.sof.view(1, 1, d).expand(b, 1, d), table[ctx[:, i]]]
    x = torch.cat(pieces, 1)
    frames = []
    for f in range(actions.shape[1]):
        sof = peer.sof + peer.action_emb.weight[actions[:, f].argmax(-1)]
        x = torch.cat([x, sof[:, None]], 1)
        frame = []
        for _ in range(n):
            tok = llm(inputs_embeds=x, use_cache=False).logits[:, -1].argmax(-1)
            frame.append(tok)
            x = torch.cat([x, table[tok][:, None]], 1)
        frames.append(torch.stack(frame, 1))
    return torch.stack(frames, 1)


@torch.no_grad()
def test_peer_top1_matches_an_uncached_greedy_loop():
    peer = _peer(torch.float64)  # float64: no near-tie can flip an argmax between the two paths
    ctx, actions = _inputs(b=2, c=2, k=2)
    expected = _reference_greedy(peer, ctx, actions)
    assert torch.equal(peer.imagine(ctx, actions, top_k=1, temperature=1.0, seed=0), expected)
    assert torch.equal(peer.imagine(ctx, actions, temperature=0.0), expected)


@torch.no_grad()
def test_peer_samples_every_code_even_llamas_default_eos():
    """Llama's default eos id (2) would be masked out by min_new_tokens; the peer has none."""
    peer = _peer()
    hook = peer.llm.lm_head.register_forward_hook(lambda m, i, out: out + 100.0 * (torch.arange(V) == 2))
    try:
        out = peer.imagine(*_inputs(), top_k=1)
    finally:
        hook.remove()
    assert bool((out == 2).all())


def test_peer_mlp_does_our_mlps_multiply_adds():
    """Closed form from the two real models: ours 2 x (d x 4d), Llama's 3 x (d x I) per layer."""
    from coco_rl.models.transformer import WorldTransformer

    cfg = TransformerConfig.tiny(vocab_size=V, tokens_per_frame=9, action_dim=A, max_frames=4)
    ours = WorldTransformer(cfg).blocks[0].mlp
    peer = peer_module.IVideoGPTPeer(cfg, A).llm.model.layers[0].mlp
    ours_macs = sum(m.weight.numel() for m in ours if isinstance(m, torch.nn.Linear))
    peer_macs = sum(m.weight.numel() for m in peer.modules() if isinstance(m, torch.nn.Linear))
    assert ours_macs == 8 * 128**2
    assert abs(peer_macs / ours_macs - 1) < 0.002  # 3 * 128 * 341 = 130,944 against 131,072


def _child(*args):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(BENCH), "--size", "tiny", "--batch", "2", "--horizon", "2", "--repeats", "3",
           "--threads", "1", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("what", [("peer",), ("tokens", "--mode", "full")])
def test_benchmark_child_times_its_repeats(what):
    res = _child("--what", *what, "--tokens-per-frame", "9")  # a 3x3 grid, as frame decoding needs
    fps = res["frames_per_s"]
    assert len(res["seconds"]) == 3 and all(t > 0 for t in res["seconds"])
    # frames/s from the seconds, by hand: batch 2 x horizon 2 frames per call
    assert fps["min"] == pytest.approx(4 / max(res["seconds"])) and fps["max"] == pytest.approx(4 / min(res["seconds"]))
    assert fps["min"] <= fps["median"] <= fps["max"]
    assert res["threads"] == 1 and res["params_m"] > 0 and res["peak_mb"] > 0


def _fake(fps: float) -> dict:
    return {"frames_per_s": {"min": fps / 2, "median": fps, "max": fps * 2}, "seconds": [1.0], "peak_mb": 100.0,
            "params_m": 1.0, "threads": 1}


def test_benchmark_table_and_record(tmp_path, monkeypatch, capsys):
    bench = _load("imagination_throughput")
    calls = []

    def fake_child(args, what, mode, batch, decoding="frame"):
        calls.append((what, mode, batch, decoding))
        if decoding == "token":
            return _fake(5.0)
        return _fake({"peer": 2.0, "env": 40.0}.get(what, {"frame": 20.0}.get(mode, 40.0)))

    monkeypatch.setattr(bench, "child", fake_child)
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # as when the script runs from its folder
    out = tmp_path / "record.json"
    bench.main(["--batches", "1", "2", "--peer", "--json", str(out)])
    assert ("peer", None, 2, "frame") in calls and ("tokens", "full", 1, "frame") in calls
    assert ("env", "nocache", 2, "frame") in calls
    assert ("tokens", "full", 1, "token") in calls  # the token-decoded model beside ours
    record = json.loads(out.read_text())
    assert record["command"] == f"python benchmarks/imagination_throughput.py --batches 1 2 --peer --json {out}"
    assert record["repeats"] == 3 and record["machine"]["cpu_count"] == os.cpu_count()
    assert len(record["commit"].split("-")[0]) == 40
    assert record["peer_tokens_per_frame"] == 64 and record["ivideogpt_future_tokens"] == 16
    imagine = [r for r in record["rows"] if r["what"] == "imagine"]
    assert [r["batch"] for r in imagine] == [1, 2]
    # medians' ratio, range from the extremes: ours 40 [20, 80], peer 2 [1, 4], token 5 [2.5, 10]
    assert imagine[0]["ratios"]["ours_over_peer"] == {"min": 5.0, "median": 20.0, "max": 80.0}
    assert imagine[0]["ratios"]["token_over_peer"] == {"min": 0.625, "median": 2.5, "max": 10.0}
    assert imagine[0]["ratios"]["ours_over_token"]["median"] == 8.0
    assert imagine[0]["ratios"]["ours_over_reencode"]["median"] == 2.0
    assert len([r for r in record["rows"] if r["what"] == "env"]) == 2
    text = capsys.readouterr().out
    assert "20.00x [5.00, 80.00]" in text and "iVideoGPT's future frames have 16" in text


def test_benchmark_end_to_end_tiny(tmp_path):
    """Every child for real at the tiny preset, one batch, one future frame, three repeats."""
    out = tmp_path / "tiny.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1",  # the checkout under test, not an installed copy
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, str(BENCH), "--batches", "1", "--horizon", "1", "--threads", "1", "--top-k", "4",
           "--no-env", "--peer", "--json", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    (row,) = json.loads(out.read_text())["rows"]
    for part in ("ours", "reencode", "token_decoding", "peer", "pixels"):
        assert len(row[part]["seconds"]) == 3, part
    for key in ("ours_over_peer", "token_over_peer", "ours_over_token", "ours_over_reencode"):
        r = row["ratios"][key]
        assert 0 < r["min"] <= r["median"] <= r["max"], key
    assert "record written to" in run.stdout


def test_repeats_must_be_positive():
    bench = _load("imagination_throughput")
    with pytest.raises(SystemExit):
        bench.parse(["--repeats", "0"])

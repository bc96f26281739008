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


def _child(*args):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(BENCH), "--size", "tiny", "--batch", "2", "--horizon", "2", "--repeats", "1",
           "--threads", "1", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("what", [("peer",), ("tokens", "--mode", "full")])
def test_benchmark_child_prints_json(what):
    res = _child("--what", *what, "--tokens-per-frame", "9")  # a 3x3 grid, as frame decoding needs
    assert res["frames_per_s"] > 0 and res["seconds"] > 0 and res["peak_mb"] > 0
    assert res["threads"] == 1 and res["params_m"] > 0


def test_benchmark_table_and_json(tmp_path, monkeypatch, capsys):
    bench = _load("imagination_throughput")
    calls = []

    def fake_child(args, what, mode, batch, decoding=None):
        calls.append((what, mode, batch, decoding))
        if decoding == "token":
            return {"frames_per_s": 5.0, "seconds": 1.0, "peak_mb": 100.0, "params_m": 1.0, "threads": 1}
        fps = {"peer": 10.0, "frame": 20.0}.get(what, {"frame": 20.0}.get(mode, 40.0))
        return {"frames_per_s": fps, "seconds": 1.0, "peak_mb": 100.0, "params_m": 1.0, "threads": 1}

    monkeypatch.setattr(bench, "child", fake_child)
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # as when the script runs from its folder
    out = tmp_path / "rows.json"
    monkeypatch.setattr(sys, "argv", ["x", "--batches", "1", "2", "--peer", "--json", str(out)])
    bench.main()
    assert ("peer", None, 2, None) in calls and ("tokens", "full", 1, None) in calls and ("env", "nocache", 2, None) in calls
    assert ("tokens", "full", 1, "token") in calls  # the token-decoded model beside ours
    rows = json.loads(out.read_text())["rows"]
    imagine = [r for r in rows if r["what"] == "imagine"]
    assert [r["batch"] for r in imagine] == [1, 2]
    assert imagine[0]["ours_over_peer"] == 4.0 and imagine[0]["ours_over_reencode"] == 2.0
    assert imagine[0]["ours_over_token"] == 8.0
    assert len([r for r in rows if r["what"] == "env"]) == 2
    assert "4.00x" in capsys.readouterr().out

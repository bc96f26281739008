import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from coco_rl.data import make_mini_ssmb
from coco_rl.data.trajectories import make_trajectory, write_trajectories
from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint
from coco_rl.evaluation.recipe import evaluate_checkpoint, parse_eval_args
from coco_rl.evaluation import branch, delta, spread_indices

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "eval_worldmodel.py"


def _squares(n, steps, seed):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        frames = torch.zeros(steps + 1, 3, 64, 64, dtype=torch.uint8)
        actions = torch.rand(steps, 4, generator=g) * 2 - 1
        x, y = torch.randint(16, 48, (2,), generator=g).tolist()
        for t in range(steps + 1):
            frames[t, :, y - 4 : y + 4, x - 4 : x + 4] = 255
            if t < steps:
                x = min(56, max(8, x + round(4 * float(actions[t, 0]))))
                y = min(56, max(8, y + round(4 * float(actions[t, 1]))))
        out.append(make_trajectory(frames, actions))
    return out


@pytest.fixture(scope="module")
def squares(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    root = write_trajectories(tmp / "squares", {"train": _squares(2, 9, 0), "test": _squares(3, 9, 1)}, source="metaworld")
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=3)), tmp / "ckpt")
    return tmp, root, ckpt


def _cos(x, y):
    """Row-wise cosine of float64 vectors; 0 where x has no direction."""
    nx, ny = x.norm(dim=-1), y.norm(dim=-1)
    return torch.where(nx > 0, (x * y).sum(-1) / (nx * ny).clamp_min(1e-300), torch.zeros_like(nx))


def _independent_delta_metrics(model, ds, k):
    """ARC_ref, ARC_inv, DE of METRICS.md computed directly: windows cut by hand, MetaWorld's
    inverse (negate dx, dy, dz) and zero action written out, one imagine call per action set."""
    ctx, acts, truth = [], [], []
    for e in range(ds.n_episodes):
        ep = ds.episode(e)
        for start in range(0, len(ep) - k + 1, k):
            ctx.append(ep["pixels"][start])
            acts.append(ep["action"][start : start + k])
            truth.append(ep["next", "pixels"][start : start + k])
    ctx, acts, truth = torch.stack(ctx), torch.stack(acts), torch.stack(truth)
    sign = torch.tensor([-1.0, -1.0, -1.0, 1.0])
    keep = torch.tensor([0.0, 0.0, 0.0, 1.0])
    with torch.no_grad():
        ref, inv, zero = (model.imagine(ctx[:, None], a)["pixels"] for a in (acts, acts * sign, acts * keep))
    f = lambda x: x.double().flatten(2) / 255  # noqa: E731
    s = ctx.double().flatten(1)[:, None] / 255
    d_gt, d_ref, d_inv, d_zero = f(truth) - s, f(ref) - s, f(inv) - s, f(zero) - s
    moved = d_gt.pow(2).sum(-1) >= 1e-8
    arc_ref = _cos(d_ref, d_gt)[moved].mean()
    arc_inv = _cos(-d_inv, d_gt)[moved].mean()
    de = d_zero.pow(2).sum(-1).mean() / d_gt.pow(2).sum(-1).mean()
    return {"ARC_ref": float(arc_ref), "ARC_inv": float(arc_inv), "DE": float(de), "n_clips": len(ctx)}


def test_eval_recipe_on_trajectories_writes_table_json_and_grid(squares, tmp_path):
    _, root, ckpt = squares
    out = subprocess.run([sys.executable, str(RECIPE), f"checkpoint={ckpt}", f"data={root}", f"out={tmp_path}",
                          "horizon=3", "lpips=none", "fvd=false", "progress=false"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "delta form, 9 clips of 3 steps, 1 sample(s) per clip (greedy)" in out.stdout
    result = json.loads((tmp_path / "metrics.json").read_text())
    from coco_rl.data import TrajectoryDataset
    from coco_rl.models import load_checkpoint

    expected = _independent_delta_metrics(load_checkpoint(ckpt).eval(), TrajectoryDataset(root, "test"), 3)
    assert expected["n_clips"] == result["metrics"]["n_clips"] == 9
    for key in ("ARC_ref", "ARC_inv", "DE"):
        assert result["metrics"][key] == pytest.approx(expected[key], rel=1e-6, abs=1e-9), key
    assert result["metrics"]["arc_inv_steps_excluded"] == 0  # MetaWorld: every step has an inverse
    assert result["columns"] == list(delta.COLUMNS)
    assert (tmp_path / "rollouts.png").read_bytes()[:4] == b"\x89PNG"


def test_readout_option_switches_the_loaded_model_only(squares, tmp_path):
    # readout=mean must score what the mean readout predicts (checked against the hand-made
    # metrics on a model switched by hand), and leave the checkpoint on disk as it was
    _, root, ckpt = squares
    from coco_rl.data import TrajectoryDataset
    from coco_rl.models import load_checkpoint

    result = evaluate_checkpoint(parse_eval_args([f"checkpoint={ckpt}", f"data={root}", f"out={tmp_path}", "horizon=3",
                                                  "lpips=none", "fvd=false", "progress=false", "readout=mean"]))
    model = load_checkpoint(ckpt).eval()
    assert model.transformer.config.readout == "argmax"
    model.transformer.set_readout("mean")
    expected = _independent_delta_metrics(model, TrajectoryDataset(root, "test"), 3)
    for key in ("ARC_ref", "ARC_inv", "DE"):
        assert result["metrics"][key] == pytest.approx(expected[key], rel=1e-6, abs=1e-9), key
    assert result["metrics"]["readout"] == "mean" and result["config"]["readout"] == "mean"
    assert json.loads((Path(ckpt) / "config.json").read_text())["model"]["transformer"]["readout"] == "argmax"
    with pytest.raises(ValueError, match="readout='median': choose argmax, mean"):
        parse_eval_args(["checkpoint=a", "data=b", "readout=median"])


def test_rollout_beyond_max_frames_slides_the_window(squares):
    # horizon 6 > the model's 3 future frames: imagine slides the context window as the env does
    _, root, ckpt = squares
    from coco_rl.data import TrajectoryDataset
    from coco_rl.models import load_checkpoint

    table = delta.evaluate(load_checkpoint(ckpt), TrajectoryDataset(root, "test"), horizon=6, progress=False)
    assert table["n_clips"] == 3 and table["horizon"] == 6


class _KnownSamples:
    """A predictor whose rollouts are constant frames of known grey levels: the greedy one
    (called without ``temperature``) is level 17 everywhere, the j-th sampled call gives
    clip i the level ``levels[i][j]``."""

    def __init__(self, levels):
        self.levels, self.calls = levels, 0

    def __call__(self, context, actions, temperature=None, generator=None):
        n, k = actions.shape[:2]
        if temperature is None:
            value = torch.full((n,), 17)
        else:
            value = torch.tensor([row[self.calls] for row in self.levels])
            self.calls += 1
        return value.view(n, 1, 1, 1, 1).expand(n, k, 3, 16, 16).to(torch.uint8)


def test_best_of_n_and_mean_by_hand(tmp_path):
    """Every true future is black, so a constant rollout at grey level v has PSNR
    -20 log10(v / 255): 51 -> 20 log10 5, 85 -> 20 log10 3, 255 -> 0 dB, and the greedy 17 ->
    20 log10 15. Clip 0 samples 51, 85, 255; clip 1 samples 255, 255, 85. Best of 3:
    (20 log10 5 + 20 log10 3) / 2 = 10 log10 15; mean of 3: ((20 log10 5 + 20 log10 3) / 3
    + 20 log10 3 / 3) / 2 = (10 / 3) log10 45."""
    import math

    from coco_rl.data import TrajectoryDataset

    frames = torch.zeros(3, 3, 16, 16, dtype=torch.uint8)
    frames[0] = 100  # s_0; the futures s_1, s_2 are black
    root = write_trajectories(tmp_path / "d", {"test": [make_trajectory(frames, torch.zeros(2, 4))]}, source="toy")
    ds = TrajectoryDataset(root, "test")
    levels = [[51, 85, 255], [255, 255, 85]]
    kw = dict(horizon=1, algebra="metaworld", context_frames=1, samples=3, progress=False)
    best = delta.evaluate(_KnownSamples(levels), ds, aggregate="best", **kw)
    mean = delta.evaluate(_KnownSamples(levels), ds, aggregate="mean", **kw)
    assert best["n_clips"] == mean["n_clips"] == 2
    assert (best["aggregate"], mean["aggregate"], best["samples"]) == ("best", "mean", 3)
    assert best["PSNR"] == pytest.approx(10 * math.log10(15), abs=1e-6)
    assert mean["PSNR"] == pytest.approx(10 / 3 * math.log10(45), abs=1e-6)
    assert best["DE"] == mean["DE"]  # controllability scores the greedy rollouts, whatever the aggregation
    greedy = delta.evaluate(_KnownSamples(levels), ds, **{**kw, "samples": 1})
    assert greedy["aggregate"] == "greedy" and greedy["PSNR"] == pytest.approx(20 * math.log10(15), abs=1e-6)


def test_eval_recipe_on_mini_ssmb(tmp_path):
    root = make_mini_ssmb(tmp_path / "d", n_train=20, n_test=30, progress=False)
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)), tmp_path / "ckpt")
    res = evaluate_checkpoint(parse_eval_args([f"checkpoint={ckpt}", f"data={root}", f"out={tmp_path / 'o'}",
                                               "max_clips=10", "progress=false"]))
    assert res["metrics"]["form"] == "branch" and res["metrics"]["n_states"] == 10
    assert res["columns"] == list(branch.COLUMNS)
    from coco_rl.data import MiniSSMB
    from coco_rl.models import load_checkpoint

    expected = _independent_branch_metrics(load_checkpoint(ckpt).eval(), MiniSSMB(root, "test"), spread_indices(30, 10))
    for key, value in expected.items():
        assert res["metrics"][key] == pytest.approx(value, rel=1e-9), key


def _independent_branch_metrics(model, ds, idx):
    """Branch-form ARC and DE of METRICS.md written out with loops over states and actions
    (left, right, forward evaluated; I(left) = right; ties count 1/n)."""
    batch = ds.branch_batch(idx, 1)
    n, cur, br = len(idx), batch["pixels"].long(), batch["branches", "pixels"].long()
    with torch.no_grad():
        preds = [model.imagine(batch["context", "pixels"], torch.eye(4)[a].expand(n, 1, 4))["pixels"][:, 0].long()
                 for a in range(4)]
    credit, valid = torch.zeros(n, 3, dtype=torch.float64), torch.ones(n, 3, dtype=torch.bool)
    for i in range(n):
        for a in range(3):
            d = [int((preds[a][i] - br[i, b]).abs().sum()) for b in range(3)]
            tied = [b for b in range(3) if d[b] == min(d)]
            credit[i, a] = (a in tied) / len(tied)
            valid[i, a] = not any(torch.equal(br[i, a], br[i, b]) for b in range(3) if b != a)
    mean = lambda cols: float((credit[:, cols] * valid[:, cols]).sum() / valid[:, cols].sum())  # noqa: E731
    energy = lambda x: float((x.double() / 255 - cur.double() / 255).pow(2).flatten(1).sum(-1).mean())  # noqa: E731
    return {"ARC_ref": mean([0, 1, 2]), "ARC_inv": mean([0, 1]), "ARC_motion": mean([2]), "ARC_rotation": mean([0, 1]),
            "DE": energy(preds[3]) / (sum(energy(br[:, b]) for b in range(3)) / 3)}


def test_eval_errors(squares, tmp_path):
    _, root, ckpt = squares
    with pytest.raises(ValueError, match="unknown option"):
        parse_eval_args(["checkpoint=a", "data=b", "colour=red"])
    with pytest.raises(ValueError, match="aggregate"):
        parse_eval_args(["checkpoint=a", "data=b", "aggregate=median"])
    with pytest.raises(ValueError, match="tasks='reach' / branches_cache='' apply with simulator_branches=true"):
        parse_eval_args(["checkpoint=a", "data=b", "tasks=reach"])
    with pytest.raises(ValueError, match="simulator_branches=true scores the greedy rollouts .* samples=4"):
        parse_eval_args(["checkpoint=a", "data=b", "simulator_branches=true", "samples=4"])
    with pytest.raises(Exception, match="no dataset"):
        evaluate_checkpoint(parse_eval_args([f"checkpoint={ckpt}", f"data={tmp_path / 'nothing'}", f"out={tmp_path}"]))
    other = write_trajectories(tmp_path / "five", {"test": [make_trajectory(torch.zeros(4, 3, 64, 64, dtype=torch.uint8),
                                                                             torch.zeros(3, 5))]}, source="robonet")
    with pytest.raises(ValueError, match="takes 4-D continuous 'metaworld' actions; the trajectory dataset .* has 5-D"):
        evaluate_checkpoint(parse_eval_args([f"checkpoint={ckpt}", f"data={other}", f"out={tmp_path}", "lpips=none", "fvd=false"]))


def test_eval_refuses_discrete_model_on_trajectories_and_the_reverse(squares, tmp_path):
    _, root, metaworld_ckpt = squares
    minigrid_ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)), tmp_path / "grid_ckpt")
    # a MiniGrid model has 4 actions like MetaWorld's 4-D ones, but discrete
    with pytest.raises(ValueError, match=r"takes 4 discrete 'minigrid' actions \('left', 'right', 'forward', 'noop'\); "
                                         r"the trajectory dataset .*squares has 4-D continuous actions"):
        evaluate_checkpoint(parse_eval_args([f"checkpoint={minigrid_ckpt}", f"data={root}", f"out={tmp_path / 'a'}",
                                             "lpips=none", "fvd=false", "progress=false"]))
    ssmb = make_mini_ssmb(tmp_path / "ssmb", n_train=10, n_test=10, progress=False)
    with pytest.raises(ValueError, match="takes 4-D continuous 'metaworld' actions; the Mini-SSMB dataset .* has 4 discrete"):
        evaluate_checkpoint(parse_eval_args([f"checkpoint={metaworld_ckpt}", f"data={ssmb}", f"out={tmp_path / 'b'}",
                                             "progress=false"]))
    with pytest.raises(ValueError, match="simulator_branches=true replays MetaWorld collections; .* is a Mini-SSMB"):
        evaluate_checkpoint(parse_eval_args([f"checkpoint={minigrid_ckpt}", f"data={ssmb}", f"out={tmp_path / 'c'}",
                                             "simulator_branches=true", "progress=false"]))


def test_write_trajectories_spills_chunks_to_disk_with_identical_result(tmp_path):
    from coco_rl.data import TrajectoryDataset

    trajs = _squares(5, 6, 7)
    one = TrajectoryDataset(write_trajectories(tmp_path / "one", {"train": trajs}, source="metaworld"))
    # a tiny chunk size forces a spill after every trajectory
    many = TrajectoryDataset(write_trajectories(tmp_path / "many", {"train": trajs}, source="metaworld", chunk_bytes=1))
    assert (one.data == many.data).all()
    assert one.stats == many.stats and not (tmp_path / "many" / ".chunks").exists()


def test_eval_recipe_converts_raw_bair_tfrecords(tmp_path):
    import numpy as np

    from coco_rl.data.readers import tfrecord as tfr

    records = []
    for traj in _squares(2, 7, 3):  # 8 frames, 7 actions -> BAIR's per-step features
        frames = torch.cat([traj["pixels"], traj["next", "pixels"][-1:]]).permute(0, 2, 3, 1).numpy()
        actions = np.concatenate([traj["action"].numpy(), np.zeros((1, 4), np.float32)])
        feats = {}
        for t in range(8):
            feats[f"{t}/action"] = actions[t]
            feats[f"{t}/endeffector_pos"] = np.zeros(3, np.float32)
            feats[f"{t}/image_aux1/encoded"] = frames[t].tobytes()
            feats[f"{t}/image_main/encoded"] = frames[t].tobytes()
        records.append(feats)
    tfr.write_tfrecord(tmp_path / "traj_0_to_1.tfrecords", records)
    torch.manual_seed(0)
    ckpt = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="bair", horizon=2)), tmp_path / "ckpt")
    res = evaluate_checkpoint(parse_eval_args([f"checkpoint={ckpt}", f"data={tmp_path}/*.tfrecords", "format=bair",
                                               f"out={tmp_path / 'o'}", "horizon=2", "lpips=none", "fvd=false",
                                               "progress=false"]))
    assert res["metrics"]["n_clips"] == 2 * 3  # 7 transitions per trajectory -> 3 windows of 2
    assert (tmp_path / "o" / "dataset" / "metadata.json").exists()


def test_eval_notes_and_errors_for_lpips_and_fvd(squares, tmp_path, monkeypatch):
    import coco_rl.metrics.lpips as lpips_mod

    _, root, ckpt = squares
    env, hub = tmp_path / "env", tmp_path / "hub"
    env.mkdir()
    monkeypatch.setenv("COCO_RL_LPIPS_WEIGHTS", str(env))
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))  # hide any cached backbone
    lpips_mod._CACHE.clear()
    base = [f"checkpoint={ckpt}", f"data={root}", f"out={tmp_path / 'o'}", "horizon=2", "progress=false"]
    res = evaluate_checkpoint(parse_eval_args(base))  # auto: both skipped, each with its reason
    notes = " ".join(res["notes"])
    assert "LPIPS skipped" in notes and "alexnet-owt-7be5be79.pth" in notes
    assert "FVD skipped" in notes and "at least 9 frames" in notes
    assert "LPIPS" not in res["columns"] and "FVD" not in res["columns"]
    with pytest.raises(ValueError, match="at least 9 frames"):
        evaluate_checkpoint(parse_eval_args(base + ["fvd=true", "lpips=none"]))
    with pytest.raises(FileNotFoundError):
        evaluate_checkpoint(parse_eval_args(base + ["fvd=false", "lpips=alex"]))
    # with a backbone file in the lookup folder LPIPS joins the table (random weights here)
    g = torch.Generator().manual_seed(0)
    convs = {0: (64, 3, 11, 11), 3: (192, 64, 5, 5), 6: (384, 192, 3, 3), 8: (256, 384, 3, 3), 10: (256, 256, 3, 3)}
    sd = {}
    for i, shape in convs.items():
        sd[f"features.{i}.weight"] = torch.randn(shape, generator=g) * 0.05
        sd[f"features.{i}.bias"] = torch.zeros(shape[0])
    torch.save(sd, env / "alexnet-owt-7be5be79.pth")
    lpips_mod._CACHE.clear()
    res = evaluate_checkpoint(parse_eval_args(base + ["fvd=false", "samples=2", "aggregate=best"]))
    assert "LPIPS" in res["columns"] and res["metrics"]["LPIPS"] >= 0 and res["metrics"]["aggregate"] == "best"
    lpips_mod._CACHE.clear()

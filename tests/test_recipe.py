import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from coco_rl.envs import CoCoWorldModelEnv
from coco_rl.training import parse_overrides, run

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "train_worldmodel.py"


def debug_args(tmp_path, *extra):
    return ["preset=debug", f"out={tmp_path / 'out'}", f"data.dir={tmp_path / 'data'}", "progress=false", *extra]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recipe")
    out = subprocess.run([sys.executable, str(RECIPE), *debug_args(tmp)], capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    return tmp, out.stdout


def test_smoke_writes_everything(smoke):
    tmp, stdout = smoke
    out = tmp / "out"
    assert "ARC_ref" in stdout and "checkpoint:" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("ARC_ref", "ARC_inv", "ARC_motion", "ARC_rotation", "DE", "DE_mse", "PSNR", "SSIM"):
        assert key in metrics["final"]
    assert [h["step"] for h in metrics["history"]] == [0, 6, 12]
    for name in ("curves.png", "predictions.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((out / "logs").rglob("*.csv"))
    env = CoCoWorldModelEnv(out / "checkpoint")
    frames = torch.zeros(1, 3, 64, 64, dtype=torch.uint8)
    assert env.rollout(2, tensordict=env.context(frames), auto_reset=False).batch_size == (2,)


def test_short_run_learns_what_an_action_blind_model_cannot(smoke, tmp_path):
    """600 steps of the main job's recipe (the cpu preset's objective and model on the tiny
    biased Mini-SSMB) pick the true branch clearly above the action-blind reference.

    The bound is a run of the action-blind predictor (the true factual future for every
    action) on the same test split, plus 0.1: three standard errors of a chance-level
    predictor over the 100 states x 3 actions (3 * sqrt(1/3 * 2/3 / 300) = 0.082).
    """
    from coco_rl.data import MiniSSMB
    from coco_rl.evaluation.references import action_blind_predictor
    from coco_rl.metrics import evaluate_controllability

    tmp, _ = smoke
    cfg = parse_overrides(["preset=debug", f"out={tmp_path / 'out'}", f"data.dir={tmp / 'data'}", "progress=false",
                           "steps=600", "tokenizer.steps=300", "eval.every=0", "eval.final_states=0"])
    final = run(cfg)["final"]
    test = MiniSSMB(tmp / "data" / "mini_ssmb_tiny", "test")
    blind = evaluate_controllability(action_blind_predictor, test, progress=False)
    assert len(test) == 100 and blind["ARC_ref"] == pytest.approx(1 / 3, abs=1e-4)  # ties score 1/n
    assert final["ARC_ref"] > blind["ARC_ref"] + 0.1, (final, blind)


def test_resume_continues_from_saved_state(smoke, tmp_path):
    tmp, _ = smoke
    # reuse the generated dataset; a short run, then a resumed longer one
    base = ["preset=debug", f"out={tmp_path / 'out'}", f"data.dir={tmp / 'data'}", "progress=false", "loss.kind=msc2"]
    first = run(parse_overrides(base + ["steps=6"]))
    assert first["meta"]["steps"] == 6
    model_state = tmp_path / "out" / "train_state"
    step, history, _ = _load_state_probe(model_state)
    assert step == 6
    second = run(parse_overrides(base + ["steps=12", "resume=true"]))
    assert second["meta"]["resumed_from"] == 6 and second["meta"]["tokenizer"] == "reused"
    assert [h["step"] for h in second["history"]] == [0, 6, 12]
    # a resume under other options is another run: refused, naming them (where and how long it runs may change)
    with pytest.raises(ValueError, match=r"another configuration \(optim.lr=0.001 there, 0.002 here, seed=0 there, 1 here\)"):
        run(parse_overrides(base + ["steps=14", "resume=true", "optim.lr=0.002", "seed=1"]))


def _load_state_probe(path):
    state = json.loads((path / "state.json").read_text())
    return state["step"], state["history"], state["meta"]


class _Killed(Exception):
    pass


def _state_tensors(path):
    from safetensors.torch import load_file

    return {**{f"model.{k}": v for k, v in load_file(str(path / "model" / "model.safetensors")).items()},
            **{f"opt.{k}": v for k, v in load_file(str(path / "optim_transformer.safetensors")).items()}}


@pytest.mark.parametrize("saves", [["eval.every=4"], ["eval.every=0", "save_every=4"]], ids=["at_evals", "save_every"])
def test_interrupted_and_resumed_run_equals_the_uninterrupted_one(smoke, tmp_path, monkeypatch, saves):
    """Killed right after writing the step-4 train state (saved at an evaluation, or by
    ``save_every`` in a run without evaluations), then resumed: the weights and every optimiser
    tensor at step 8 are bit-identical to those of the run that was never stopped, and the
    resumed run's training time includes the time before the cut."""
    from coco_rl.training import trainer

    tmp, _ = smoke
    # cf_fraction < 1 and coco: the loss draws random sub-batches and counterfactual actions too
    base = ["preset=debug", f"data.dir={tmp / 'data'}", "progress=false", "loss.kind=coco", "loss.cf_fraction=0.5",
            f"tokenizer.init={tmp / 'out' / 'tokenizer'}", "steps=8", *saves, "eval.states=8",
            "eval.final_states=8", "eval.grid_states=1"]
    run(parse_overrides(base + [f"out={tmp_path / 'whole'}"]))

    real_save = trainer._save_state

    saved = []

    def save_then_die(path, cfg, model, updater, history, meta, seconds):
        real_save(path, cfg, model, updater, history, meta, seconds)
        saved.append(updater.step)
        if updater.step == 4:
            raise _Killed

    monkeypatch.setattr(trainer, "_save_state", save_then_die)
    with pytest.raises(_Killed):
        run(parse_overrides(base + [f"out={tmp_path / 'cut'}"]))
    assert saved == [4] and _load_state_probe(tmp_path / "cut" / "train_state")[0] == 4
    before = json.loads((tmp_path / "cut" / "train_state" / "state.json").read_text())["train_seconds"]
    assert before > 0
    monkeypatch.setattr(trainer, "_save_state", real_save)
    resumed = run(parse_overrides(base + [f"out={tmp_path / 'cut'}", "resume=true"]))
    assert resumed["meta"]["resumed_from"] == 4 and resumed["meta"]["train_seconds"] > before

    whole = _state_tensors(tmp_path / "whole" / "train_state")
    cut = _state_tensors(tmp_path / "cut" / "train_state")
    assert sorted(whole) == sorted(cut)
    assert any(k.startswith("opt.") and k.endswith("exp_avg_sq") for k in whole)
    for key in whole:
        assert torch.equal(whole[key], cut[key]), key
    assert _load_state_probe(tmp_path / "whole" / "train_state")[0] == _load_state_probe(tmp_path / "cut" / "train_state")[0] == 8


def test_weight_decay_groups_of_the_tiny_model():
    """Decayed: the matrices of the linear maps; not decayed: layer norms, biases, embeddings.
    Counts written out from the architecture (transformer.py), not from the grouping code."""
    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.optim import decay_param_groups

    for algebra in ("minigrid", "metaworld"):  # discrete (nn.Embedding) and continuous (nn.Linear) action embedding
        model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra=algebra))
        c = model.transformer.config
        d, v, n_layer, frames, slots, a = c.n_embd, c.vocab_size, c.n_layer, c.max_frames, c.frame_len, c.action_dim
        assert not c.bias  # the tiny preset: no biases in linear layers and layer norms
        # per block: qkv (d x 3d), proj (d x d), mlp (d x 4d, 4d x d); lm_head (d x V); reward and termination heads (d x 1)
        decayed = n_layer * (3 * d * d + d * d + 8 * d * d) + d * v + 2 * d
        # token (V x d), frame (max_frames x d), slot (frame_len x d), two start-of-frame vectors (d),
        # the action embedding (A x d); ln1, ln2 per block and ln_f (weights of d); the two heads' biases
        not_decayed = v * d + frames * d + slots * d + 2 * d + a * d + (2 * n_layer + 1) * d + 2
        # frame decoding's depthwise 3x3 grid convolution per block (4d kernels of 3x3 and 4d biases)
        assert c.uses_grid_conv
        not_decayed += n_layer * (4 * d * 9 + 4 * d)
        groups = decay_param_groups(model.transformer, 0.01)
        got = [sum(p.numel() for p in g["params"]) for g in groups]
        assert got == [decayed, not_decayed], algebra
        assert [g["weight_decay"] for g in groups] == [0.01, 0.0]
        assert all(p.ndim == 2 for p in groups[0]["params"])  # matrices only
        total = sum(p.numel() for p in model.transformer.parameters())
        assert sum(got) == total and len(groups[0]["params"]) + len(groups[1]["params"]) == len(list(model.transformer.parameters()))


def test_bad_options():
    with pytest.raises(ValueError, match="unknown option"):
        parse_overrides(["colour=red"])
    with pytest.raises(ValueError, match="expected int"):
        parse_overrides(["steps=many"])
    with pytest.raises(ValueError, match="loss.kind="):
        parse_overrides(["loss.kind=dreamer"])
    with pytest.raises(ValueError, match="unknown preset"):
        parse_overrides(["preset=huge"])
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["steps"])
    with pytest.raises(ValueError, match="decoder_steps"):
        parse_overrides(["tokenizer.decoder_steps=-1"])
    with pytest.raises(ValueError, match="save_every=-5"):
        parse_overrides(["save_every=-5"])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_cpu_processes(smoke, tmp_path):
    tmp, _ = smoke
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(RECIPE), "preset=debug", f"out={tmp_path / 'ddp'}",
           f"data.dir={tmp / 'data'}", "progress=false", "steps=4", "tokenizer.steps=3", "eval.every=0"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert metrics["meta"]["world_size"] == 2 and metrics["meta"]["steps"] == 4


def test_init_warm_starts_from_a_checkpoint(smoke, tmp_path):
    tmp, _ = smoke
    from coco_rl.models import load_checkpoint

    base = ["preset=debug", f"data.dir={tmp / 'data'}", "progress=false", "eval.every=0"]
    pre = load_checkpoint(tmp / "out" / "checkpoint")
    # zero steps of fine-tuning: the model is exactly the checkpoint it started from
    res = run(parse_overrides(base + [f"out={tmp_path / 'ft0'}", f"init={tmp / 'out' / 'checkpoint'}", "steps=0"]))
    got = load_checkpoint(res["checkpoint"])
    for (k, a), b in zip(pre.state_dict().items(), got.state_dict().values()):
        assert torch.equal(a, b), k
    assert res["meta"]["init"] == str(tmp / "out" / "checkpoint")
    # a few steps with the counterfactual ramp and a sub-batch change the weights
    res = run(parse_overrides(base + [f"out={tmp_path / 'ft'}", f"init={tmp / 'out' / 'checkpoint'}", "steps=3",
                                      "loss.cf_warmup=2", "loss.cf_fraction=0.5"]))
    moved = load_checkpoint(res["checkpoint"]).transformer.lm_head.weight
    assert not torch.equal(moved, pre.transformer.lm_head.weight)
    with pytest.raises(ValueError, match="differs"):
        run(parse_overrides(base + [f"out={tmp_path / 'bad'}", f"init={tmp / 'out' / 'checkpoint'}", "model.context_frames=2"]))


def _square_trajectories(n_episodes, steps, seed):
    """A white square moved by the (dx, dy) of a MetaWorld-style 4-D action."""
    from coco_rl.data.trajectories import make_trajectory

    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n_episodes):
        pos = torch.randint(16, 48, (2,), generator=g)
        actions = (torch.rand(steps, 4, generator=g) * 2 - 1)
        frames = torch.zeros(steps + 1, 3, 64, 64, dtype=torch.uint8)
        for t in range(steps + 1):
            x, y = pos.tolist()
            frames[t, :, y - 4 : y + 4, x - 4 : x + 4] = 255
            if t < steps:
                pos = (pos + (actions[t, :2] * 4).round().long()).clamp(8, 56)
        out.append(make_trajectory(frames, actions))
    return out


def test_recipe_trains_on_a_trajectory_dataset(tmp_path):
    from coco_rl.data.trajectories import write_trajectories

    root = write_trajectories(tmp_path / "squares", {"train": _square_trajectories(6, 10, 0),
                                                     "test": _square_trajectories(2, 10, 1),
                                                     "val": _square_trajectories(1, 10, 3)}, source="metaworld",
                             algebra="metaworld")
    res = run(parse_overrides(["preset=debug", f"data.name={root}", f"out={tmp_path / 'out'}", "progress=false",
                               "loss.kind=coco", "eval.horizon=3", "steps=4", "eval.every=2", "tokenizer.decoder_steps=3"]))
    assert res["meta"]["decoder_steps"] == 3 and res["meta"]["decoder_seconds"] > 0  # the refinement ran
    final = res["final"]
    for key in ("ARC_ref", "ARC_inv", "DE", "DE_mse", "PSNR", "SSIM"):
        assert key in final and final[key] == final[key], key  # present and not NaN
    assert final["horizon"] == 3 and final["n_clips"] == 6  # 2 episodes x floor(10 / 3) windows
    assert res["columns"] == ["ARC_ref", "ARC_inv", "DE", "DE_mse", "PSNR", "SSIM"]
    assert (tmp_path / "out" / "predictions.png").read_bytes()[:4] == b"\x89PNG"
    env = CoCoWorldModelEnv(res["checkpoint"])
    assert env.action_spec.shape[-1] == 4
    assert json.loads((root / "metadata.json").read_text())["algebra"] == "metaworld"


def test_the_model_algebra_comes_from_the_dataset_metadata(tmp_path):
    from coco_rl.data import open_dataset
    from coco_rl.data.storage import DatasetError
    from coco_rl.data.trajectories import write_trajectories

    # a source no table knows: the recorded algebra alone decides
    root = write_trajectories(tmp_path / "mystery", {"train": _square_trajectories(2, 4, 2)}, source="mystery",
                              algebra="metaworld")
    assert open_dataset(root).algebra_name == "metaworld"
    # an older dataset (no "algebra" field): a clear error naming the field and the fix
    meta_path = root / "metadata.json"
    meta = json.loads(meta_path.read_text())
    del meta["algebra"]
    meta_path.write_text(json.dumps(meta))
    cfg = ["preset=debug", f"data.name={root}", f"out={tmp_path / 'o'}", "progress=false", "steps=0", "eval.every=0"]
    with pytest.raises(DatasetError, match=r"no 'algebra' field .*add \"algebra\": NAME .*or pass data.algebra=NAME"):
        run(parse_overrides(cfg))
    # recorded as null (no preset fits): the same advice
    meta["algebra"] = None
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="records no action algebra"):
        run(parse_overrides(cfg))
    # an unknown name is refused when written, and a preset of the wrong size too
    with pytest.raises(ValueError, match="algebra='dreamer'"):
        write_trajectories(tmp_path / "bad", {"train": _square_trajectories(1, 4, 3)}, source="x", algebra="dreamer")
    with pytest.raises(ValueError, match="algebra='robonet' takes 5-D actions, the trajectories have 4-D"):
        write_trajectories(tmp_path / "bad", {"train": _square_trajectories(1, 4, 3)}, source="x", algebra="robonet")


def test_converted_and_generated_datasets_record_their_algebra(tmp_path):
    import numpy as np

    from coco_rl.data import open_dataset
    from coco_rl.data.mini_ssmb import make_mini_ssmb
    from coco_rl.data.readers.convert import convert

    src = tmp_path / "npz"
    src.mkdir()
    g = np.random.default_rng(0)
    for i in range(3):  # BAIR's preprocessed layout: aux1_image [T, H, W, 3] uint8, action [T, 4]
        np.savez(src / f"traj_{i}.npz", aux1_image=g.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8),
                 action=g.normal(size=(5, 4)).astype(np.float32))
    bair = convert("bair-npz", src, tmp_path / "bair", test_fraction=0.0, progress=False, image_size=16)
    assert json.loads((bair / "metadata.json").read_text())["algebra"] == "bair"
    assert open_dataset(bair).algebra_name == "bair"
    # algebra=None records that no preset fits; a name overrides the format's default
    other = convert("bair-npz", src, tmp_path / "none", test_fraction=0.0, progress=False, image_size=16,
                    algebra=None)
    assert json.loads((other / "metadata.json").read_text())["algebra"] is None
    named = convert("bair-npz", src, tmp_path / "mw", test_fraction=0.0, progress=False, image_size=16,
                    algebra="metaworld")
    assert open_dataset(named).algebra_name == "metaworld"
    mini = make_mini_ssmb(tmp_path / "mini", 8, 4, progress=False)
    assert json.loads((mini / "metadata.json").read_text())["algebra"] == "minigrid"
    assert open_dataset(mini).algebra_name == "minigrid"


def test_tokenizer_frames_hold_the_agent_on_the_goal_tile(ssmb_train):
    import numpy as np

    from coco_rl.envs.minigrid import GOAL, MiniGridState, next_state, render_state
    from coco_rl.training.trainer import tokenizer_frames

    data = ssmb_train.data
    frames = tokenizer_frames(data)
    ends = data["next", "done"][:].flatten()
    assert len(frames) == len(data) + int(ends.sum())  # every state, and every episode's last frame
    terminated = data["next", "terminated"][:].flatten().nonzero().flatten()
    assert len(terminated) > 0
    # the simulator's own frame after each goal-reaching step (rendered from the recorded state)
    for i in terminated.tolist():
        layout = data["state", "layout"][i].numpy()
        s = MiniGridState(layout, tuple(data["state", "agent_pos"][i].tolist()), int(data["state", "agent_dir"][i]))
        after = next_state(s, int(data["action"][i].argmax()))
        assert layout[after.agent_pos[1], after.agent_pos[0]] == GOAL  # on the tile
        want = torch.from_numpy(np.ascontiguousarray(render_state(after).transpose(2, 0, 1)))
        assert bool((frames == want).flatten(1).all(1).any()), f"state {i}: the agent-on-goal frame is missing"
        assert not bool((data["pixels"][:] == want).flatten(1).all(1).any())  # and no state's pixels hold it


def test_recipe_options_of_the_metaworld_fix(tmp_path):
    from coco_rl.data.trajectories import write_trajectories
    from coco_rl.models.checkpoint import load_checkpoint
    from coco_rl.training.trainer import describe_objective

    root = write_trajectories(tmp_path / "squares", {"train": _square_trajectories(6, 10, 0),
                                                     "test": _square_trajectories(2, 10, 1),
                                                     "val": _square_trajectories(1, 10, 3)}, source="metaworld",
                             algebra="metaworld")
    opts = ["preset=debug", f"data.name={root}", f"out={tmp_path / 'out'}", "progress=false", "loss.kind=baseline",
            "eval.horizon=3", "steps=3", "eval.every=3", "model.transformer.detach_heads=true", "model.transformer.reward_head=slots", "model.transformer.readout=mean",
            "loss.lambda_pix=100", "loss.lambda_reward=0.5"]
    cfg = parse_overrides(opts)
    assert (cfg.loss.lambda_pix, cfg.loss.lambda_reward) == (100.0, 0.5)
    assert "objective: baseline (reference cross-entropy + decoded pixels x100 + reward x0.5)" in describe_objective(cfg)
    assert "objective: baseline (reference cross-entropy only)" in describe_objective(
        parse_overrides(["preset=debug", "loss.kind=baseline"]))
    res = run(cfg)
    tf = load_checkpoint(res["checkpoint"]).config.transformer
    assert (tf.detach_heads, tf.reward_head, tf.readout) == (True, "slots", "mean")
    logged = tmp_path / "out" / "logs" / "scalars" / "train"
    assert (logged / "loss_pix.csv").is_file() and (logged / "pix_mse.csv").is_file()


# ---------------------------------------------------------------- preset=metaworld
def test_data_metaworld_is_collected_once_and_trains_with_the_preset(tmp_path, monkeypatch):
    from coco_rl.data import metaworld as metaworld_data
    from coco_rl.data.trajectories import write_trajectories
    from coco_rl.models.checkpoint import load_checkpoint

    calls = []

    def fake_collect(root, **kwargs):  # the simulator is not needed to test the hook
        calls.append((Path(root), kwargs))
        return write_trajectories(root, {"train": _square_trajectories(6, 10, 0), "test": _square_trajectories(2, 10, 1)},
                                  source="metaworld", algebra="metaworld")

    monkeypatch.setattr(metaworld_data, "collect_metaworld", fake_collect)
    small = ["preset=metaworld", f"data.dir={tmp_path / 'data'}", "progress=false", "steps=3", "tokenizer.steps=3",
             "tokenizer.decoder_steps=2", "optim.batch=4", "tokenizer.batch=8", "eval.horizon=3", "eval.grid_states=2"]
    res = run(parse_overrides([*small, f"out={tmp_path / 'a'}"]))
    # the collection of the docs' command: 50 + 2 episodes per task, action repeat 4, half the steps random
    assert calls == [(tmp_path / "data" / "metaworld_explore50",
                      {"episodes_per_task": 50, "test_episodes_per_task": 2, "noise": 0.1, "action_repeat": 4,
                       "explore": 0.5, "seed": 0, "progress": False})]
    trained = load_checkpoint(res["checkpoint"]).config
    assert (trained.context_frames, trained.transformer.readout, trained.transformer.copy_logit) == (2, "mean", 6.0)
    assert res["final"]["horizon"] == 3
    run(parse_overrides([*small, f"out={tmp_path / 'b'}", "loss.kind=coco"]))
    assert len(calls) == 1  # present now: not collected again


def test_readout_is_decoding_only_the_weights_do_not_depend_on_it(tmp_path):
    """Without the cycle term no training step decodes greedily, so a model trained with
    ``readout=mean`` has the weights of one trained with ``argmax``: the recorded argmax models
    evaluated with the mean readout are what ``preset=metaworld`` trains."""
    from coco_rl.data.trajectories import write_trajectories
    from coco_rl.models.checkpoint import load_checkpoint

    root = write_trajectories(tmp_path / "squares", {"train": _square_trajectories(6, 10, 0),
                                                     "test": _square_trajectories(2, 10, 1),
                                                     "val": _square_trajectories(1, 10, 3)}, source="metaworld",
                             algebra="metaworld")
    states = {}
    for readout in ("argmax", "mean"):
        res = run(parse_overrides(["preset=debug", f"data.name={root}", f"out={tmp_path / readout}", "progress=false",
                                   "loss.kind=coco", "loss.lambda_mir=0", "model.context_frames=2", "horizon=2", "eval.horizon=3",
                                   "steps=4", "eval.every=2", f"model.transformer.readout={readout}"]))
        states[readout] = load_checkpoint(res["checkpoint"]).state_dict()
    assert states["argmax"].keys() == states["mean"].keys()
    for key, value in states["argmax"].items():
        assert torch.equal(value, states["mean"][key]), key

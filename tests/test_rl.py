"""coco_rl.rl: random shifts, the n-step frame-stacked batches, DrQ-v2 on TD3Loss, the MBPO
imagined buffer, the recipe end to end (MetaWorld with MUJOCO_GL=egl) and its errors."""

import importlib.util
import json

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs import CatFrames

from coco_rl.cli import set_options
from coco_rl.rl import DrQV2Agent, DrQV2Config, HistoryStack, MBPOConfig, RandomShift, WorldModelLearner, linear_std
from coco_rl.rl.config import parse_overrides
from coco_rl.rl.mbpo import IMAGINED_KEYS
from coco_rl.rl.replay import EpisodeWriter, NStepFrameStack, make_storage, toy_episode, transition_buffer

SPEC = Bounded(-1.0, 1.0, (4,))


# ---------------------------------------------------------------- RandomShift
def test_random_shift_closed_form():
    x = torch.randint(0, 256, (5, 9, 12, 10), dtype=torch.uint8)
    pad = 3
    padded = F.pad(x.float(), (pad, pad, pad, pad), mode="replicate")
    dx = torch.tensor([0, 6, 3, 1, 5])
    dy = torch.tensor([6, 0, 3, 2, 4])
    out = RandomShift.shift(x, dx, dy, pad)
    assert out.dtype == torch.uint8 and out.shape == x.shape
    for i in range(5):
        # a shift by (dx, dy) is the padded image sliced at column dx, row dy
        assert torch.equal(out[i].float(), padded[i, :, dy[i] : dy[i] + 12, dx[i] : dx[i] + 10])
    assert torch.equal(RandomShift.shift(x, torch.full((5,), pad), torch.full((5,), pad), pad), x)  # the centre


def test_random_shift_transform_draws_from_its_generator():
    x = torch.rand(4, 2, 6, 8, 8)  # [B, K, C, H, W]: image_dims=4 moves the K frames of a sample together
    t = RandomShift(pad=2, in_keys=["a", "b"], image_dims=4, seed=7)
    out = t(TensorDict(a=x, b=x.clone(), batch_size=[4]))
    gen = torch.Generator().manual_seed(7)
    draws = []
    for _ in ("a", "b"):
        dx = torch.randint(0, 5, (4,), generator=gen)
        dy = torch.randint(0, 5, (4,), generator=gen)
        draws.append((dx, dy))
    for key, (dx, dy) in zip(("a", "b"), draws):
        want = RandomShift.shift(x.reshape(4, 12, 8, 8), dx, dy, 2).reshape(x.shape)
        assert torch.equal(out[key], want)
    assert not torch.equal(out["a"], out["b"])  # every key draws its own shifts
    with pytest.raises(ValueError, match="pad must be >= 0, got -1"):
        RandomShift(pad=-1)


# ---------------------------------------------------------------- replay
def test_nstep_frame_stack_closed_form_and_catframes():
    gamma, k, n = 0.5, 3, 3
    td = toy_episode(9, batch=2)  # frame i is filled with i, reward i at step i
    td["next", "terminated"][1, -1] = True
    td["next", "done"][1, -1] = True
    out = NStepFrameStack(k, n, gamma)(td[:, 4:9])  # slices of frame_stack - 1 + n_step = 5: t = 6
    t = 6
    assert out["pixels_stack"][:, ::3, 0, 0].tolist() == [[4, 5, 6]] * 2
    assert out["next", "pixels_stack"][:, ::3, 0, 0].tolist() == [[7, 8, 9]] * 2
    assert out["next", "pixels"][:, 0, 0, 0].tolist() == [9, 9]
    assert out["next", "reward"].flatten().tolist() == [t + gamma * (t + 1) + gamma**2 * (t + 2)] * 2
    assert out["steps_to_next_obs"].tolist() == [n, n]
    assert out["next", "terminated"].flatten().tolist() == [False, True]  # the window's, not t's
    assert out["next", "done"].flatten().tolist() == [True, True]  # row 0 is truncated at its end
    # the stacks are CatFrames' (channels, oldest first)
    cat = CatFrames(N=k, dim=-3, in_keys=["pixels", ("next", "pixels")], out_keys=["s", ("next", "s")])
    ref = td[:, 4:9].clone()
    ref.names = [None, "time"]
    ref = cat(ref)
    assert torch.equal(ref["s"][:, k - 1], out["pixels_stack"])
    assert torch.equal(ref["next", "s"][:, -1], out["next", "pixels_stack"])


def test_episode_writer_interleaved_workers():
    # two workers whose trajectory ids coincide (Ray numbers them per worker), episodes of 4 steps
    # delivered in chunks of 2: every episode must be written whole and contiguous
    storage = make_storage(100)
    writer = EpisodeWriter(storage)
    eps = toy_episode(4, batch=2)
    eps["pixels"][1] += 100  # tell the workers apart
    eps.set(("collector", "traj_ids"), torch.zeros(2, 4, dtype=torch.long))
    assert writer.extend(eps[:, :2]) == 0 and writer.pending == 4
    assert writer.extend(eps[:, 2:]) == 8 and writer.pending == 0
    data = storage[:8]
    assert data["episode"].tolist() == [0] * 4 + [1] * 4
    assert data["step"].tolist() == [0, 1, 2, 3] * 2
    assert data["pixels"][:, 0, 0, 0].tolist() == [0, 1, 2, 3, 100, 101, 102, 103]
    assert ("collector", "traj_ids") not in data.keys(True)


def test_history_stack_reset_and_step():
    hs = HistoryStack(3)
    frame = torch.full((2, 3, 4, 4), 5.0)
    out = hs._reset(TensorDict({}, batch_size=[2]), TensorDict(pixels=frame, batch_size=[2]))
    assert torch.equal(out["pixels_stack"], frame.repeat(1, 3, 1, 1))  # no context: the frame repeated
    given = torch.arange(9.0).view(1, 9, 1, 1).expand(2, 9, 4, 4)
    out = hs._reset(TensorDict(pixels_stack=given, batch_size=[2]), TensorDict(pixels=frame, batch_size=[2]))
    assert torch.equal(out["pixels_stack"], given)  # real context frames fill the stack
    nxt = hs._step(out, TensorDict(pixels=frame, batch_size=[2]))
    assert nxt["pixels_stack"][0, :, 0, 0].tolist() == [3, 4, 5, 6, 7, 8, 5, 5, 5]


# ---------------------------------------------------------------- DrQ-v2
def _agent_and_batch(**cfg):
    agent = DrQV2Agent(SPEC, (3, 16, 16), DrQV2Config(**{**DrQV2Config.debug().to_dict(), **cfg}), seed=0)
    storage = make_storage(100)
    EpisodeWriter(storage).add_episodes(toy_episode(10, batch=3, size=16))
    torch.manual_seed(0)
    batch = transition_buffer(storage, 16, agent.config.frame_stack, agent.config.n_step, agent.config.gamma).sample()
    return agent, batch


@pytest.mark.parametrize("stride, side", [(1, 25), (2, 3)])
def test_encoder_stride_output_size(stride, side):
    # 64 -> 31 (3x3, stride 2, no padding), then floor((n - 3) / stride) + 1 three times
    from coco_rl.rl.drqv2 import PixelEncoder

    enc = PixelEncoder(9, channels=32, layers=4, stride=stride)
    assert enc(torch.zeros(2, 9, 64, 64, dtype=torch.uint8)).shape == (2, 32 * side * side)
    with pytest.raises(ValueError, match="conv_stride"):
        DrQV2Config(conv_stride=0)


def test_drqv2_soft_update_closed_form():
    agent, batch = _agent_and_batch(tau=0.05)
    target_before = agent.loss.target_qvalue_network_params.clone()
    agent.update(batch)
    online = agent.loss.qvalue_network_params
    target = agent.loss.target_qvalue_network_params
    for key, value in target.items(True, True):
        want = (1 - 0.05) * target_before[key] + 0.05 * online[key].detach()
        torch.testing.assert_close(value, want)


def test_drqv2_critic_loss_decreases_and_actor_shares_policy():
    agent, batch = _agent_and_batch(lr=1e-3, shift_pad=0)
    first = agent.update(batch)["loss_critic"]
    for _ in range(100):  # a fixed batch and slowly moving targets: regression toward the n-step targets
        last = agent.update(batch)["loss_critic"]
    assert last < 0.2 * first
    # the policy acts with the weights the loss trains (no copy)
    p = next(agent.actor.parameters())
    assert any(v.data_ptr() == p.data_ptr() for v in agent.loss.actor_network_params.values(True, True))
    with pytest.raises(KeyError, match="lacks"):
        agent.update(batch.exclude("pixels_stack"))


def test_noise_schedule_closed_form():
    cfg = DrQV2Config.debug()  # std 1.0 -> 0.1 over 200 frames
    agent = DrQV2Agent(SPEC, (3, 16, 16), cfg, seed=0)
    for frames, std in ((0, 1.0), (100, 0.55), (200, 0.1), (300, 0.1)):
        agent.set_frames(frames)
        assert linear_std(frames, 1.0, 0.1, 200) == pytest.approx(std)
        assert float(agent.exploration.sigma) == pytest.approx(std, abs=1e-5)  # TorchRL's annealing
        assert agent.loss.policy_noise == pytest.approx(std)  # the target smoothing noise follows it
    paper = DrQV2Config.paper()
    assert [linear_std(f, paper.std_init, paper.std_end, paper.std_frames) for f in (0, 50_000, 100_000)] == \
        pytest.approx([1.0, 0.55, 0.1])
    with pytest.raises(ValueError, match="frames go forward only"):
        agent.set_frames(10)


# ---------------------------------------------------------------- MBPO
def test_imagined_buffer_data_contract():
    real = make_storage(200)
    eps = toy_episode(8, batch=3, size=64)
    EpisodeWriter(real).add_episodes(eps)
    cfg = MBPOConfig.debug()
    learner = WorldModelLearner(real, cfg, frame_stack=3, seed=0)
    agent = DrQV2Agent(SPEC, (3, 64, 64), DrQV2Config.debug(), seed=0)
    imagined = EpisodeWriter(make_storage(200), keys=IMAGINED_KEYS)
    written = learner.imagine(agent.policy, imagined)
    length = 3 - 1 + cfg.horizon
    assert written == cfg.rollouts * length
    data = imagined.storage[:written].reshape(cfg.rollouts, length)
    keys = set(data.exclude("index").keys(True, True))
    assert keys == set(IMAGINED_KEYS) | {"episode", "step"}
    assert data["pixels"].shape == (cfg.rollouts, length, 3, 64, 64) and data["pixels"].dtype == torch.uint8
    assert data["next", "pixels"].shape == data["pixels"].shape and data["next", "pixels"].dtype == torch.uint8
    assert data["action"].shape == (cfg.rollouts, length, 4) and bool((data["action"].abs() <= 1).all())
    for key in ("reward", "done", "terminated", "truncated"):
        assert data["next", key].shape == (cfg.rollouts, length, 1)
    # the prefix is real (frames 0..7 of a toy episode are filled with their index) and the first
    # imagined step starts from the real frame after it; only the last step is truncated
    real_start = data["pixels"][:, 2, 0, 0, 0]
    assert torch.equal(data["pixels"][:, 0, 0, 0, 0], real_start - 2)
    assert torch.equal(data["next", "pixels"][:, 1, 0, 0, 0], real_start)
    assert data["next", "truncated"][..., 0].tolist() == [[False] * (length - 1) + [True]] * cfg.rollouts
    assert not data["next", "terminated"].any()
    # the agent's batches come out of it as out of the real buffer
    batch = transition_buffer(imagined.storage, 4, 3, 3, 0.99).sample()
    assert batch["pixels_stack"].shape == (4, 9, 64, 64)


def test_clip_horizon_shortens_the_clips_not_the_rollouts():
    real = make_storage(200)
    EpisodeWriter(real).add_episodes(toy_episode(8, batch=3, size=64))
    cfg = set_options(MBPOConfig.debug(), {"horizon": 5, "clip_horizon": 2})
    learner = WorldModelLearner(real, cfg, frame_stack=3, seed=0)
    assert learner.model.config.transformer.max_frames == 1 + 2  # the window: 1 context frame + 2
    assert learner.clips.sample()["pixels"].shape[1] == 1 - 1 + 2  # clips of 2 transitions
    learner.update_transformer()
    agent = DrQV2Agent(SPEC, (3, 64, 64), DrQV2Config.debug(), seed=0)
    imagined = EpisodeWriter(make_storage(200), keys=IMAGINED_KEYS)
    assert learner.imagine(agent.policy, imagined) == cfg.rollouts * (3 - 1 + 5)  # still 5 imagined steps
    with pytest.raises(ValueError, match="clip_horizon must be >= 0"):
        MBPOConfig(clip_horizon=-1)


# ---------------------------------------------------------------- configuration errors
def test_config_errors_name_the_value():
    with pytest.raises(ValueError, match="algo='ppo': choose drqv2 or mbpo"):
        parse_overrides(["algo=ppo"])
    with pytest.raises(ValueError, match="mbpo.loss.kind='msc2'"):
        parse_overrides(["mbpo.loss.kind=msc2"])
    with pytest.raises(ValueError, match=r"unknown option 'world_model' \(did you mean 'mbpo.loss.kind'\?\)|unknown option 'world_model'"):
        parse_overrides(["world_model=coco"])
    with pytest.raises(ValueError, match="mbpo.model.transformer.max_frames is not set directly"):
        parse_overrides(["mbpo.model.transformer.max_frames=5"])
    with pytest.raises(ValueError, match="backend='slurm'"):
        parse_overrides(["backend=slurm"])
    with pytest.raises(ValueError, match="unknown option 'colour'"):
        parse_overrides(["colour=red"])
    with pytest.raises(ValueError, match="collect_steps=7 must divide episode_steps=100"):
        parse_overrides(["collect_steps=7"])
    with pytest.raises(ValueError, match="mbpo.horizon=2 < agent.n_step=3"):
        parse_overrides(["algo=mbpo", "mbpo.horizon=2"])
    with pytest.raises(ValueError, match="hidden_dim must be >= 1, got 0"):
        parse_overrides(["agent.hidden_dim=0"])
    with pytest.raises(ValueError, match=r"did you mean 'agent.hidden_dim'"):
        parse_overrides(["hidden_dim=16"])


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_backend_without_ray_names_the_extra():
    from coco_rl.rl.runner import ray_options

    with pytest.raises(ImportError, match=r"coco_rl\[ray\]"):
        ray_options(parse_overrides(["backend=ray", "workers=2"]))


# ---------------------------------------------------------------- the recipe (MetaWorld)
def _metaworld_or_skip():
    pytest.importorskip("metaworld")
    from coco_rl.envs import MetaWorldPixelEnv

    try:
        env = MetaWorldPixelEnv("reach", seed=0, max_steps=2)
        env.reset()
        env.close()
    except RuntimeError as e:  # no usable OpenGL backend on this machine
        pytest.skip(f"MuJoCo offscreen rendering unavailable: {e}")


def test_unknown_task_names_it():
    _metaworld_or_skip()
    from coco_rl.rl.runner import check_task

    assert check_task("reach-v3") == "reach"
    with pytest.raises(ValueError, match="task='make-coffee' is not a MetaWorld v3 task"):
        check_task("make-coffee")


@pytest.mark.parametrize("algo", ["drqv2", "mbpo"])
def test_recipe_debug_end_to_end(tmp_path, algo):
    _metaworld_or_skip()
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    from mbpo_metaworld import main

    out = tmp_path / algo
    args = ["preset=debug", f"algo={algo}", f"out={out}", "progress=false", "task=reach"]
    result = main(args + ["total_frames=40"])
    assert result["frames"] == 40 and [h["frames"] for h in result["history"]] == [0, 40]
    for name in ("metrics.json", "success.png", "state/state.json", "state/agent.safetensors", "state/real/buffer.json"):
        assert (out / name).is_file(), name
    assert (out / "logs" / "scalars" / "eval" / "success_rate.csv").is_file()
    assert result["agent_updates"] > 0
    if algo == "mbpo":
        assert result["world_model_updates"]["transformer"] > 0 and result["imagined_transitions"] > 0
    # where the session's time went: the timed parts are disjoint pieces of the loop
    parts = result["session_seconds_by_part"]
    want = {"collect", "agent_updates", "evaluate"} | ({"wm_pretrain", "imagine"} if algo == "mbpo" else set())
    assert want <= set(parts) and all(v >= 0 for v in parts.values())
    assert sum(v for k, v in parts.items() if k != "demos") <= result["session_seconds"] + 1e-3
    # a second session continues the first: the real buffer and the counters come back
    with pytest.raises(FileExistsError, match="resume=true"):
        main(args + ["total_frames=60"])
    more = main(args + ["total_frames=60", "resume=true"])
    assert more["frames"] == 60 and more["resumes"] == 1 and more["agent_updates"] > result["agent_updates"]
    assert [h["frames"] for h in more["history"]] == [0, 40, 60]
    state = json.loads((out / "state" / "state.json").read_text())
    assert json.loads((out / "state" / "real" / "buffer.json").read_text())["n"] == 30  # 60 frames / repeat 2
    assert state["frames"] == 60
    _check_world_model_export(out, algo, tmp_path)
    with pytest.raises(ValueError, match=r"agent.hidden_dim=32 there, 64 here"):
        main(args + ["total_frames=80", "resume=true", "agent.hidden_dim=64"])
    # a CoCo weight changes an MBPO-CoCo run, not a DrQ-v2 one (nor an MBPO-baseline one)
    if algo == "mbpo":
        with pytest.raises(ValueError, match=r"mbpo.loss.lambda_mir=0.0 there, 0.3 here"):
            main(args + ["total_frames=80", "resume=true", "mbpo.loss.lambda_mir=0.3"])
    else:
        assert main(args + ["total_frames=80", "resume=true", "mbpo.loss.lambda_mir=0.3"])["frames"] == 80


@pytest.mark.parametrize("algo", ["drqv2", "mbpo"])
def test_one_seed_gives_one_run(tmp_path, algo):
    # Two runs of one seed must write the same transitions and weights: the collector's
    # first episode once started from an unseeded reset, so its object and goal positions
    # (and, through them, every later update) differed from run to run.
    _metaworld_or_skip()
    from safetensors.torch import load_file

    from coco_rl.rl.runner import run

    def once(name):
        out = tmp_path / name
        run(parse_overrides(["preset=debug", f"algo={algo}", "task=reach", "total_frames=40", "progress=false",
                             f"out={out}"]))
        weights = {str(f.relative_to(out / "state")): load_file(f) for f in sorted((out / "state").rglob("*.safetensors"))}
        return TensorDict.load_memmap(out / "state" / "real" / "data"), weights

    (data_a, weights_a), (data_b, weights_b) = once("a"), once("b")
    assert data_a.batch_size == data_b.batch_size and data_a.batch_size[0] > 10  # the collector's episodes too
    for key in (("state",), ("pixels",), ("action",), ("next", "reward")):
        assert torch.equal(data_a[key], data_b[key]), key
    # the agent's (and MBPO's world model's) weights
    assert "agent.safetensors" in weights_a and (algo == "drqv2" or "world_model/model.safetensors" in weights_a)
    assert weights_a.keys() == weights_b.keys()
    for name in weights_a:
        assert weights_a[name].keys() == weights_b[name].keys(), name
        assert all(torch.equal(weights_a[name][k], weights_b[name][k]) for k in weights_a[name]), name


def test_a_resumed_run_ignores_only_the_options_it_never_reads():
    from coco_rl.rl.runner import _unused_options

    drq = {"algo": "drqv2", "seed": 0, "agent.lr": 1e-4, "mbpo.loss.kind": "coco", "mbpo.loss.lambda_mir": 0.1}
    assert _unused_options(drq) == {"mbpo.loss.kind", "mbpo.loss.lambda_mir"}
    base = {"algo": "mbpo", "mbpo.loss.kind": "baseline", "mbpo.loss.lambda_mir": 0.1, "mbpo.lr": 3e-4}
    assert _unused_options(base) == {f"mbpo.loss.{k}" for k in ("lambda_zero", "lambda_mir", "lambda_cyc", "cf_fraction",
                                                                "cf_warmup", "cycle_context", "cycle_target")}
    assert _unused_options({**base, "mbpo.loss.kind": "coco"}) == set()


def test_a_state_of_the_flat_mbpo_config_reads_as_the_nested_one():
    """A state saved before MBPO's config was composed (flat names, ``wm_`` prefixes) is the same
    run as the nested config of those values: it resumes, and its world model exports."""
    from coco_rl.rl.runner import config_differences

    cfg = parse_overrides(["preset=debug", "algo=mbpo", "mbpo.model.transformer.copy_logit=6", "mbpo.batch=3"])
    flat_mbpo = {"world_model": "coco", "wm_size": "tiny", "wm_init": "", "context_frames": 1, "horizon": 3,
                 "clip_horizon": 0, "tokenizer_norm": "group", "tokenizer_kernel": 3, "copy_logit": 6.0,
                 "pretrain_updates": 2, "rollout_every": 10, "rollouts": 2, "transformer_every": 4, "tokenizer_every": 8,
                 "wm_batch": 3, "tokenizer_batch": 4, "wm_lr": 3e-4, "tokenizer_lr": 1e-3, "weight_decay": 0.01,
                 "imagined_fraction": 0.5, "imagined_capacity": 1000, "temperature": 1.0, "top_k": 10,
                 "lambda_zero": 1.0, "lambda_mir": 0.0, "lambda_cyc": 0.0, "cf_fraction": 0.25,
                 "detach_heads": True, "reward_head": "slots"}
    saved = {**cfg.to_dict(), "mbpo": flat_mbpo}
    assert config_differences(saved, cfg) == ""
    assert config_differences({**saved, "mbpo": {**flat_mbpo, "wm_batch": 5}}, cfg) == "mbpo.batch=5 there, 3 here"


def _check_world_model_export(out, algo, tmp_path):
    """The run's ``world_model/`` checkpoint holds the weights of its saved state (read
    straight from the safetensors file), as does an export of that state elsewhere."""
    from safetensors.torch import load_file

    from coco_rl.models import load_checkpoint
    from coco_rl.rl.runner import export_world_model

    if algo != "mbpo":
        assert not (out / "world_model").exists()
        with pytest.raises(ValueError, match="only MBPO runs have a world model"):
            export_world_model(out)
        return
    saved = load_file(str(out / "state" / "world_model" / "model.safetensors"))
    for folder in (out / "world_model", export_world_model(out, tmp_path / "exported")):
        model = load_checkpoint(folder)
        assert model.config.transformer.max_frames == 1 + MBPOConfig.debug().train_horizon
        state = model.state_dict()
        assert set(state) == set(saved)
        for key, value in state.items():
            assert torch.equal(value, saved[key]), key
        meta = json.loads((folder / "config.json").read_text())["training"]
        assert meta["source"] == "mbpo" and meta["frames"] == 60 and meta["task"] == "reach"
    # the eval recipe scores the run's world_model/ against the simulator, on the run's task only
    from coco_rl.data.metaworld import collect_metaworld
    from coco_rl.evaluation.recipe import evaluate_checkpoint, parse_eval_args

    data = collect_metaworld(tmp_path / "mw", tasks=["reach", "push"], episodes_per_task=1, test_episodes_per_task=1,
                             max_steps=4, image_size=64, seed=0, action_repeat=2, progress=False)
    result = evaluate_checkpoint(parse_eval_args([f"checkpoint={out / 'world_model'}", f"data={data}", "horizon=2",
                                                  "simulator_branches=true", "tasks=reach", "progress=false",
                                                  f"out={tmp_path / 'branches'}"]))
    assert result["metrics"]["n_clips"] == 2  # reach's 4 test steps, K = 2


def test_world_model_init_from_a_checkpoint(tmp_path):
    from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint

    real = make_storage(50)
    EpisodeWriter(real).add_episodes(toy_episode(8, batch=1, size=64))
    from coco_rl.rl.mbpo import world_model_config

    cfg = MBPOConfig.debug()
    trained = CoCoWorldModel(world_model_config(cfg))
    path = save_checkpoint(trained, tmp_path / "ckpt")
    learner = WorldModelLearner(real, set_options(cfg, {"init": str(path)}), seed=1)
    for key, value in trained.state_dict().items():
        assert torch.equal(learner.model.state_dict()[key], value)
    with pytest.raises(ValueError, match=r"differs from this run's in transformer.max_frames \(4 there, 5 here\)"):
        WorldModelLearner(real, set_options(cfg, {"init": str(path), "horizon": 4}))
    # a main-job checkpoint (linear reward head on the trunk's gradient): the error names the options to set
    plain = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=cfg.horizon)),
                            tmp_path / "plain")
    with pytest.raises(ValueError, match=r"set mbpo.model.transformer.detach_heads=False "
                                         r"mbpo.model.transformer.reward_head=linear$"):
        WorldModelLearner(real, set_options(cfg, {"init": str(plain)}))
    WorldModelLearner(real, set_options(cfg, {"init": str(plain), "model.transformer.detach_heads": False,
                                              "model.transformer.reward_head": "linear"}))


def _encoder_residual_kernels(learner):
    """The kernel sizes of the tokenizer encoder's residual convolutions (width in = width out)."""
    return {m.kernel_size for m in learner.model.tokenizer.encoder.modules()
            if isinstance(m, torch.nn.Conv2d) and m.in_channels == m.out_channels}


def test_world_model_takes_the_metaworld_recipe_tokenizer_and_copy_logit(tmp_path):
    """MBPO can build (and start from) the main job's MetaWorld recipe: per-patch tokenizer
    (1x1 residual convolutions, per-position norm), the copy logit, two context frames."""
    from coco_rl.models import CoCoWorldModel, save_checkpoint
    from coco_rl.models.tokenizer import ChannelNorm
    from coco_rl.rl.mbpo import world_model_config

    real = make_storage(50)
    EpisodeWriter(real).add_episodes(toy_episode(8, batch=1, size=64))
    recipe = {"model.context_frames": 2, "clip_horizon": 2, "model.tokenizer.encoder_norm": "channel",
              "model.tokenizer.encoder_kernel": 1, "model.transformer.copy_logit": 6.0}
    cfg = set_options(MBPOConfig.debug(), recipe)
    learner = WorldModelLearner(real, cfg, seed=0)
    assert _encoder_residual_kernels(learner) == {(1, 1)}
    assert _encoder_residual_kernels(WorldModelLearner(real, MBPOConfig.debug(), seed=0)) == {(3, 3)}
    assert any(isinstance(m, ChannelNorm) for m in learner.model.tokenizer.encoder.modules())
    assert learner.model.config.transformer.copy_logit == 6.0
    assert learner.clips.sample()["pixels"].shape[1] == 2 - 1 + 2  # clips of ctx 2 + 2 steps
    learner.update_transformer()
    path = save_checkpoint(CoCoWorldModel(world_model_config(cfg)), tmp_path / "recipe")
    WorldModelLearner(real, set_options(cfg, {"init": str(path)}))
    with pytest.raises(ValueError, match=r"set mbpo.model.transformer.copy_logit=6.0$"):
        WorldModelLearner(real, set_options(cfg, {"init": str(path), "model.transformer.copy_logit": 0.0}))
    with pytest.raises(ValueError, match="kernel"):
        set_options(cfg, {"model.tokenizer.encoder_kernel": 5})
    with pytest.raises(ValueError, match="'batch'"):
        set_options(cfg, {"model.tokenizer.encoder_norm": "batch"})


def test_the_documented_pretraining_command_gives_mbpo_s_world_model():
    """docs/rl.md's pretraining command (``preset=metaworld ... model.transformer.reward_head=slots
    model.transformer.readout=argmax``) trains the world model that MBPO with the recipe's options
    builds, so ``mbpo.init=`` takes it."""
    from coco_rl.rl.mbpo import world_model_config as mbpo_world_model
    from coco_rl.training import parse_overrides as train_overrides
    from coco_rl.training.trainer import world_model_config as trained_world_model

    pretrained = trained_world_model(train_overrides(
        ["preset=metaworld", "data.name=data/metaworld_r2explore50", "model.transformer.reward_head=slots",
         "model.transformer.readout=argmax"]), "metaworld")
    mbpo = parse_overrides(["algo=mbpo", "demos=5", "mbpo.model.context_frames=2", "mbpo.clip_horizon=2",
                            "mbpo.model.tokenizer.encoder_norm=channel", "mbpo.model.tokenizer.encoder_kernel=1",
                            "mbpo.model.transformer.copy_logit=6"]).mbpo
    assert pretrained == mbpo_world_model(mbpo)
    # the preset's own readout and reward head are another model for mbpo.init
    assert trained_world_model(train_overrides(["preset=metaworld"]), "metaworld") != mbpo_world_model(mbpo)


def test_imagined_reward_clamped_to_the_trained_range():
    real = make_storage(50)
    EpisodeWriter(real).add_episodes(toy_episode(8, batch=1, size=64))  # rewards 0..7
    learner = WorldModelLearner(real, MBPOConfig.debug(), seed=0)
    big = torch.tensor([[-3.0], [0.5], [30.0]])
    assert torch.equal(learner.imagined_reward(big), torch.sign(big) * torch.expm1(big.abs()))  # nothing seen yet
    for _ in range(3):
        learner.update_transformer()
    low, high = learner.reward_range.tolist()
    assert 0.0 <= low and high <= torch.log1p(torch.tensor(7.0)).item() + 1e-6
    out = learner.imagined_reward(big)
    assert out.min() >= torch.expm1(torch.tensor(low)) - 1e-6 and out.max() <= torch.expm1(torch.tensor(high)) + 1e-5

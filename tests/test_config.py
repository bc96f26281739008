"""The composed configs and their command line (``coco_rl.cli``, ``coco_rl.training.config``)."""

import dataclasses
import json
from pathlib import Path

import pytest

from coco_rl.cli import flatten, parse, set_options
from coco_rl.training import parse_overrides

ROOT = Path(__file__).resolve().parents[1]

# the flat option names of the recipe before its config was composed -> their dotted keys now
RENAMED = {
    "loss": "loss.kind", "decoding": "model.transformer.decoding", "grid_conv": "model.transformer.grid_conv",
    "detach_heads": "model.transformer.detach_heads", "reward_head": "model.transformer.reward_head",
    "readout": "model.transformer.readout", "copy_logit": "model.transformer.copy_logit", "data": "data.name",
    "data_dir": "data.dir", "algebra": "data.algebra", "policy": "data.policy", "tokenizer_steps": "tokenizer.steps",
    "decoder_steps": "tokenizer.decoder_steps", "decoder_lr": "tokenizer.decoder_lr", "tokenizer": "tokenizer.init",
    "tokenizer_norm": "model.tokenizer.encoder_norm", "tokenizer_kernel": "model.tokenizer.encoder_kernel",
    "batch": "optim.batch", "tokenizer_batch": "tokenizer.batch", "lr": "optim.lr", "tokenizer_lr": "tokenizer.lr",
    "warmup": "optim.warmup", "weight_decay": "optim.weight_decay", "context_frames": "model.context_frames",
    **{k: f"loss.{k}" for k in ("lambda_ref", "lambda_cyc", "lambda_zero", "lambda_mir", "lambda_reward", "lambda_pix",
                                "cf_fraction", "cycle_context", "cycle_target", "cf_warmup")},
    "eval_every": "eval.every", "eval_states": "eval.states", "eval_horizon": "eval.horizon",
    "final_eval_states": "eval.final_states", "grid_states": "eval.grid_states",
}
# the model sizes: the transformer widths and tokenizers of transformer.py's and tokenizer.py's presets
SIZES = {"tiny": {"model.transformer.n_layer": 4, "model.transformer.n_head": 4, "model.transformer.n_embd": 128,
                  "model.tokenizer.channels": 64, "model.tokenizer.res_blocks": 1},
         "small": {"model.transformer.n_layer": 6, "model.transformer.n_head": 8, "model.transformer.n_embd": 256,
                   "model.tokenizer.channels": 64, "model.tokenizer.res_blocks": 1}}
RETIRED_AT_DEFAULT = {"factored_head": False, "cycle_gate": 0.0}


def as_flat_before(cfg) -> dict:
    """The config ``cfg`` under the flat names of before (for comparison with what was recorded)."""
    now = flatten(cfg)
    flat = {old: now[new] for old, new in RENAMED.items()}
    flat.update(preset=now["preset"], out=now["out"], steps=now["steps"], horizon=now["horizon"], init=now["init"],
                seed=now["seed"], device=now["device"], resume=now["resume"], save_every=now["save_every"],
                progress=now["progress"], **RETIRED_AT_DEFAULT)
    flat["size"] = next(name for name, fields in SIZES.items() if all(now[k] == v for k, v in fields.items()))
    flat["tokenizer_grid"] = 0 if now["model.tokenizer.grid"] == 8 else now["model.tokenizer.grid"]
    return flat


def test_cpu_preset_keeps_the_main_jobs_values():
    """The main job (no options: the ``cpu`` preset) trains what it trained before the config was
    composed: every value below is the flat ``TrainConfig()`` of then, written out by hand."""
    before = {'preset': 'cpu', 'loss': 'coco', 'size': 'tiny', 'decoding': 'frame', 'grid_conv': True,
              'factored_head': False, 'detach_heads': False, 'reward_head': 'linear', 'readout': 'argmax',
              'copy_logit': 0.0, 'data': 'small', 'data_dir': 'data', 'algebra': 'auto', 'policy': 'state',
              'out': 'outputs/train_worldmodel', 'steps': 2000, 'tokenizer_steps': 800, 'decoder_steps': 0,
              'decoder_lr': 0.001, 'tokenizer': '', 'tokenizer_grid': 0, 'tokenizer_norm': 'group',
              'tokenizer_kernel': 3, 'batch': 16, 'tokenizer_batch': 64, 'lr': 0.001, 'tokenizer_lr': 0.002,
              'warmup': 100, 'weight_decay': 0.01, 'horizon': 1, 'context_frames': 1, 'lambda_ref': 1.0,
              'lambda_cyc': 0.0, 'lambda_zero': 1.0, 'lambda_mir': 0.1, 'lambda_reward': 1.0, 'lambda_pix': 0.0,
              'cf_fraction': 0.25, 'cycle_context': 'rollout', 'cycle_target': 'start', 'cycle_gate': 0.0,
              'cf_warmup': 0, 'init': '', 'eval_every': 300, 'eval_states': 300, 'eval_horizon': 0,
              'final_eval_states': 0, 'grid_states': 6, 'seed': 0, 'device': 'cpu', 'resume': False,
              'save_every': 0, 'progress': True}
    cfg = parse_overrides([])
    assert as_flat_before(cfg) == before
    # the model's window: 1 context frame + K = 1; the heads' termination weight as the losses had it
    assert cfg.model.transformer.max_frames == 2 and cfg.loss.lambda_termination == 0.1
    # and the options the flat config did not have: the logger, the termination weight (the losses'
    # 0.1), the model's architecture (the tiny preset's, above) and the fields the run derives
    new = set(flatten(cfg)) - set(RENAMED.values()) - set(before)
    assert new == {"logger", "loss.lambda_termination", "model.algebra",
                   *(f"model.tokenizer.{k}" for k in ("image_size", "grid", "channels", "res_blocks", "pixel_channels",
                                                      "levels")),
                   *(f"model.transformer.{k}" for k in ("vocab_size", "tokens_per_frame", "action_dim", "discrete",
                                                        "max_frames", "n_layer", "n_head", "n_embd", "dropout", "bias",
                                                        "code_levels", "refine_layers", "refine_passes", "refine_threshold"))}
    assert (flatten(cfg)["model.tokenizer.pixel_channels"], flatten(cfg)["model.transformer.dropout"]) == (16, 0.0)


def test_loss_defaults_are_the_papers_and_the_presets_override_them():
    """The paper's weights (§3.2-3.3: lambda_cyc = lambda_zero = 1, lambda_mir = 0.1, every clip
    gets the counterfactual branches) are LossConfig's and so the losses' own."""
    from coco_rl.models import CoCoWorldModel, WorldModelConfig
    from coco_rl.objectives import CoCoLoss, LossConfig
    from coco_rl.training.config import TrainConfig

    paper = {"kind": "coco", "lambda_ref": 1.0, "lambda_cyc": 1.0, "lambda_zero": 1.0, "lambda_mir": 0.1,
             "cf_fraction": 1.0, "cycle_context": "rollout", "cycle_target": "start"}
    assert {k: getattr(LossConfig(), k) for k in paper} == paper
    loss = CoCoLoss(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)))
    assert (loss.lambda_cyc, loss.cf_fraction, loss.lambda_mir) == (1.0, 1.0, 0.1)
    assert TrainConfig().loss == LossConfig()  # the dataclass default: the paper's objective
    cpu = TrainConfig.cpu().loss  # the main job changes two fields, nothing else
    assert {f.name for f in dataclasses.fields(cpu) if getattr(cpu, f.name) != getattr(LossConfig(), f.name)} == {
        "lambda_cyc", "cf_fraction"}


_LOCATION = ("out", "tokenizer", "progress", "data", "preset")


def test_metaworld_preset_is_the_recorded_recipe():
    """``preset=metaworld`` trains what issue 11's three-seed study recorded (its runs' own
    configs, written by the recipe into the committed record): the baseline as it is, CoCo with
    ``loss.kind=coco``. Only places, the preset's name and the greedy readout differ."""
    from coco_rl.training.trainer import _dataset_root

    record = ROOT / "benchmarks" / "results" / "paired" / "metaworld_local50_ctx2k2_zero_dec" / "seed0"
    for run_name, extra in (("baseline", []), ("coco__no_mirror_term", ["loss.kind=coco"])):
        recorded = json.loads((record / run_name / "metrics.json").read_text())["meta"]["config"]
        cfg = parse_overrides(["preset=metaworld", *extra])
        mine = as_flat_before(cfg)
        differ = {k for k in recorded if k not in _LOCATION and recorded[k] != mine[k]}
        if run_name == "baseline":
            differ.discard("lambda_mir")  # the plain loss reads no mirror weight
        assert differ == {"readout"}, {k: (recorded[k], mine[k]) for k in differ}
        assert (recorded["readout"], cfg.model.transformer.readout) == ("argmax", "mean")
        assert _dataset_root(cfg) == Path(recorded["data"])  # data/metaworld_explore50


def test_dotted_overrides_and_their_errors():
    cfg = parse_overrides(["model.transformer.copy_logit=6", "loss.lambda_cyc=1", "preset=debug", "horizon=2",
                           "model.tokenizer.levels=8,5,5,5", "resume=on"])
    assert (cfg.preset, cfg.model.transformer.copy_logit, cfg.loss.lambda_cyc, cfg.resume) == ("debug", 6.0, 1.0, True)
    assert cfg.model.transformer.max_frames == 3 and cfg.optim.batch == 8  # derived from horizon; the preset's
    with pytest.raises(ValueError, match=r"unknown option 'cf_fraction' \(did you mean 'loss.cf_fraction'\?\)"):
        parse_overrides(["cf_fraction=1"])
    with pytest.raises(ValueError, match=r"did you mean 'model.transformer.copy_logit'"):
        parse_overrides(["model.transformer.copy_logits=6"])
    with pytest.raises(ValueError, match="loss is a group of options; set one of loss.kind, loss.lambda_ref"):
        parse_overrides(["loss=baseline"])
    with pytest.raises(ValueError, match="model.transformer.max_frames is not set directly"):
        parse_overrides(["model.transformer.max_frames=9"])
    with pytest.raises(ValueError, match=r"option resume='maybe': expected true or false"):
        parse_overrides(["resume=maybe"])
    with pytest.raises(ValueError, match=r"option loss.lambda_cyc='high': expected float"):
        parse_overrides(["loss.lambda_cyc=high"])
    with pytest.raises(ValueError, match=r"loss.cf_fraction must be in \(0, 1\], got 2.0"):
        parse_overrides(["loss.cf_fraction=2"])  # the nested config's own check runs on the set value
    with pytest.raises(ValueError, match="decoding must be 'frame' or 'token'"):
        parse_overrides(["model.transformer.decoding=pixel"])
    with pytest.raises(ValueError, match="logger='paper'"):
        parse_overrides(["logger=paper"])
    with pytest.raises(ValueError, match=r"unknown option 'model.transformer.factored_head'"):
        parse_overrides(["model.transformer.factored_head=true"])  # retired


def test_set_options_copies():
    from coco_rl.models import WorldModelConfig

    base = WorldModelConfig.preset("tiny")
    token = set_options(base, {"transformer.decoding": "token", "context_frames": 2})
    assert (token.transformer.decoding, token.context_frames) == ("token", 2)
    assert (base.transformer.decoding, base.context_frames) == ("frame", 1)
    with pytest.raises(ValueError, match="unknown option 'transformer.depth'"):
        set_options(base, {"transformer.depth": 2})


def test_logger_choice(tmp_path, monkeypatch):
    import importlib.util

    from coco_rl.loggers import make_logger

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ImportError, match=r"logger=wandb needs the 'wandb' package: pip install 'coco_rl\[wandb\]'"):
        make_logger("wandb", tmp_path)
    log = make_logger("csv", tmp_path, name="x")
    log.log_scalar("eval/ARC_ref", 0.5, step=2)
    rows = (tmp_path / "x" / "scalars" / "eval" / "ARC_ref.csv").read_text().split()
    assert rows == ["2,0.5"]


def test_a_checkpoint_config_with_a_retired_field(tmp_path):
    """A checkpoint written while ``factored_head`` existed loads when the field holds its no-op
    value (false); true is an error that names the field and what to do."""
    from coco_rl.models import CoCoWorldModel, WorldModelConfig, load_checkpoint, save_checkpoint

    path = save_checkpoint(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)), tmp_path / "ckpt")
    config = json.loads((path / "config.json").read_text())
    for value, loads in ((False, True), (True, False)):
        config["model"]["transformer"]["factored_head"] = value
        (path / "config.json").write_text(json.dumps(config))
        if loads:
            assert load_checkpoint(path).config == WorldModelConfig.preset("tiny", horizon=1)
        else:
            with pytest.raises(Exception, match=r"transformer.factored_head=True is a retired option.*retrain"):
                load_checkpoint(path)


def test_every_recipe_takes_the_logger_option(tmp_path):
    """logger= (logger=csv the default) in the training, evaluation, planning and RL configs, and
    --logger for the decoder refinement, whose scalars land in a CSV beside its checkpoint."""
    import importlib.util

    from coco_rl.evaluation.recipe import parse_eval_args
    from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint
    from coco_rl.planning.recipe import parse_plan_args
    from coco_rl.rl.config import parse_overrides as rl_overrides

    assert parse_overrides(["logger=tensorboard"]).logger == "tensorboard"
    assert rl_overrides(["logger=mlflow"]).logger == "mlflow"
    assert parse_plan_args(["logger=wandb"]).logger == "wandb"
    assert parse_eval_args(["checkpoint=c", "data=d", "logger=csv"]).logger == "csv"
    for parse_args in (parse_overrides, rl_overrides, parse_plan_args):
        with pytest.raises(ValueError, match="logger='txt'"):
            parse_args(["logger=txt"])
    spec = importlib.util.spec_from_file_location("refine", ROOT / "recipes" / "refine_decoder.py")
    refine = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(refine)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1))
    a, b = save_checkpoint(model, tmp_path / "a"), save_checkpoint(model, tmp_path / "b")
    refine.main(["--checkpoint", str(a), "--decoder-from", str(b), "--out", str(tmp_path / "refined")])
    assert (tmp_path / "refined_logs").is_dir()  # the CSV logger's folder (no scalar: nothing was trained)

"""Configuration of ``recipes/train_worldmodel.py``: a tree of dataclasses, presets, and
dotted ``key=value`` overrides (:mod:`coco_rl.cli`).

``TrainConfig`` composes the world model's own config (``model``: a
:class:`~coco_rl.models.WorldModelConfig`, the one its checkpoint stores), the objective
(``loss``: a :class:`~coco_rl.objectives.LossConfig`, the paper's defaults), the world
model's optimiser (``optim``), the tokenizer phase (``tokenizer``), the data (``data``) and
the evaluations (``eval``). The keys a run is named by stay at the top: ``preset``, ``out``,
``steps``, ``horizon`` (the training window, which sets the model's window too), ``init``,
``seed``, ``device``, ``resume``, ``save_every``, ``progress``, ``logger``.

Examples:
    >>> from coco_rl.training.config import TrainConfig, parse_overrides
    >>> cfg = parse_overrides(["preset=debug", "loss.kind=msc2", "steps=20", "resume=true",
    ...                        "model.transformer.copy_logit=6"])
    >>> cfg.loss.kind, cfg.steps, cfg.resume, cfg.optim.batch, cfg.model.transformer.copy_logit
    ('msc2', 20, True, 8, 6.0)
    >>> parse_overrides(["lambda_cyc=1"])
    Traceback (most recent call last):
    ...
    ValueError: unknown option 'lambda_cyc' (did you mean 'loss.lambda_cyc'?); options are: ...
    >>> parse_overrides(["loss=baseline"])
    Traceback (most recent call last):
    ...
    ValueError: option loss=baseline: loss is a group of options; set one of loss.kind, ...
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

from ..cli import flatten, flatten_dict, parse
from ..loggers import check_logger
from ..models import WorldModelConfig
from ..objectives import LossConfig

__all__ = ["TrainConfig", "DataConfig", "OptimConfig", "TokenizerPhase", "EvalConfig", "parse_overrides", "PRESETS",
           "METAWORLD_COLLECTION", "DERIVED",
           "FLAT_NAMES", "RETIRED", "recorded_options"]

METAWORLD_COLLECTION = {"episodes_per_task": 50, "test_episodes_per_task": 2, "noise": 0.1, "action_repeat": 4,
                        "explore": 0.5, "seed": 0}
"""``data.name=metaworld``: the ``collect_metaworld`` options of ``<data.dir>/metaworld_explore50`` (the 6 paper
tasks, 50 train, 2 test and 2 val episodes each, the noisy expert with half its steps uniform random, 4 simulator
steps per recorded step), the collection of issue 11's MetaWorld studies:
``python -m coco_rl.data.metaworld --root data/metaworld_explore50 --episodes 50 --action-repeat 4 --explore 0.5``."""

DERIVED = {
    "model.transformer.max_frames": "the run sets it to model.context_frames + horizon",
    "model.algebra": "the dataset's metadata names it (data.algebra overrides it for trajectory datasets)",
    **{f"model.transformer.{name}": "WorldModelConfig syncs it from model.tokenizer and the action algebra"
       for name in ("vocab_size", "code_levels", "tokens_per_frame", "action_dim", "discrete")},
}
"""Model fields that other options determine: setting one is an error that says which."""


@dataclass
class DataConfig:
    """Where the clips come from."""

    name: str = "small"
    """Mini-SSMB size (``tiny`` | ``small`` | ``full`` = 30k/3k), ``metaworld`` (the library's MetaWorld collection, ``METAWORLD_COLLECTION``) or the path of a dataset (Mini-SSMB or trajectories)."""
    dir: str = "data"
    """Where generated datasets live (``<dir>/mini_ssmb_<name>``, ``<dir>/metaworld_explore50``)."""
    algebra: str = "auto"
    """Action algebra (``minigrid``, ``metaworld``, ``bair``, ``robonet``); ``auto`` reads it from the dataset."""
    policy: str = "state"
    """Behaviour policy when Mini-SSMB is generated (``state`` is the biased default)."""


@dataclass
class OptimConfig:
    """The world model's optimiser (AdamW, linear warm-up then cosine decay)."""

    batch: int = 16
    """Clips per world-model step (per process)."""
    lr: float = 1e-3
    """Peak world-model learning rate."""
    warmup: int = 100
    """Warm-up steps of both schedules (the tokenizer's too)."""
    weight_decay: float = 0.01
    """AdamW weight decay (not on norms, biases or embeddings)."""


@dataclass
class TokenizerPhase:
    """Phase 1: the tokenizer (its architecture is ``model.tokenizer``)."""

    steps: int = 800
    """Tokenizer optimisation steps (skipped when ``out`` already holds a trained tokenizer)."""
    batch: int = 64
    """Frames per tokenizer step (per process)."""
    lr: float = 2e-3
    """Peak tokenizer learning rate."""
    init: str = ""
    """Path of a trained tokenizer checkpoint to reuse instead of training one."""
    decoder_steps: int = 0
    """Steps refining the decoder on the frozen encoder's codes after the tokenizer phase (``coco_rl.training.decoder``; only when this run trains its tokenizer): sharper frames, the same codes."""
    decoder_lr: float = 1e-3
    """Peak learning rate of the decoder refinement."""

    def __post_init__(self):
        for name in ("steps", "decoder_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"tokenizer.{name}={getattr(self, name)}: a number of steps >= 0")


@dataclass
class EvalConfig:
    """The controllability evaluations: the curves and the final table."""

    every: int = 300
    """Steps between evaluations on ``states`` val states (the curves; 0: none; the final evaluation alone scores test)."""
    states: int = 300
    """Val states of each curve evaluation."""
    horizon: int = 0
    """Rollout steps of the delta-form evaluation on trajectory datasets (0: ``horizon``)."""
    final_states: int = 0
    """Test states of the final evaluation (0: the whole split)."""
    grid_states: int = 6
    """Test states shown in the frame grid: half of them blocked forward moves (``branch.grid_indices``; Mini-SSMB)."""


@dataclass
class TrainConfig:
    """Everything the main job needs; ``preset`` picks the defaults the other keys override."""

    preset: str = ""
    """The preset this config was built from (``debug``, ``cpu``, ``metaworld``, ``full``; empty: the dataclass defaults)."""
    out: str = "outputs/train_worldmodel"
    """Output folder: checkpoint, metrics, plots, frame grid, resumable state."""
    steps: int = 2000
    """World-model optimisation steps."""
    horizon: int = 1
    """K: future steps per training window (the paper trains on two-frame clips: K = 1); the model's window is ``model.context_frames + horizon``."""
    init: str = ""
    """Checkpoint to start from (tokenizer and transformer weights): fine-tune a pretrained model, as the paper does."""
    seed: int = 0
    device: str = "cpu"
    resume: bool = False
    """Continue from ``<out>/train_state`` after an interruption."""
    save_every: int = 0
    """Steps between saves of ``<out>/train_state`` besides those at each evaluation (0: none), so that a run without curves can resume."""
    progress: bool = True
    """tqdm progress bars."""
    logger: str = "csv"
    """Where the scalars go: ``csv`` (``<out>/logs/``), ``tensorboard``, ``wandb`` or ``mlflow`` (TorchRL's loggers)."""
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    """The world model (what its checkpoint stores); ``DERIVED`` lists the fields the run sets."""
    loss: LossConfig = field(default_factory=LossConfig)
    """The objective (``loss.kind``) and its weights."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    tokenizer: TokenizerPhase = field(default_factory=TokenizerPhase)
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon={self.horizon}: a training window of >= 1 future steps")
        if self.save_every < 0:
            raise ValueError(f"save_every={self.save_every}: a number of steps >= 0 (0: save at evaluations only)")
        check_logger(self.logger)
        self.sync()

    def sync(self) -> None:
        """Set the model fields the run determines (``DERIVED``): its window is the training window."""
        self.model.transformer.max_frames = self.model.context_frames + self.horizon

    @classmethod
    def cpu(cls) -> "TrainConfig":
        """The default: a small Mini-SSMB and the tiny model, well inside 15 minutes on 2 cores. Its
        objective is CoCo without the cycle term (it slows the turns; docs/training.md) and with the
        counterfactual branches on a quarter of each batch."""
        return cls(preset="cpu", loss=LossConfig(lambda_cyc=0.0, cf_fraction=0.25))

    @classmethod
    def debug(cls) -> "TrainConfig":
        """Seconds on a CPU: the smoke test of every code path (the ``cpu`` preset, tiny budgets)."""
        return dataclasses.replace(
            cls.cpu(), preset="debug", steps=12, data=DataConfig(name="tiny"), optim=OptimConfig(batch=8, warmup=2),
            tokenizer=TokenizerPhase(steps=10, batch=16),
            eval=EvalConfig(every=6, states=24, final_states=48, grid_states=3), out="outputs/train_worldmodel_debug")

    @classmethod
    def metaworld(cls) -> "TrainConfig":
        """Issue 11's MetaWorld recipe (docs/studies/metaworld.md): the library's
        MetaWorld collection with half its steps random (``data.name=metaworld``, collected when
        missing), the per-patch tokenizer and a decoder refined on its codes, two context frames,
        two-step windows, the heads detached, the copy logit, the mean readout; 7,000 steps,
        about an hour from nothing on 2 CPU cores. The plain loss: CoCo (``loss.kind=coco``, its zero
        term only here) tied it over 3 seeds and takes 1.2-1.5x the time."""
        model = WorldModelConfig(context_frames=2)
        model.tokenizer.encoder_norm, model.tokenizer.encoder_kernel = "channel", 1
        model.transformer.copy_logit, model.transformer.detach_heads, model.transformer.readout = 6.0, True, "mean"
        base = cls.cpu()
        return dataclasses.replace(
            base, preset="metaworld", data=DataConfig(name="metaworld"), model=model, horizon=2, steps=7000,
            loss=dataclasses.replace(base.loss, kind="baseline", lambda_mir=0.0),
            tokenizer=TokenizerPhase(steps=2000, decoder_steps=2000), eval=EvalConfig(every=0, horizon=4),
            out="outputs/train_worldmodel_metaworld")

    @classmethod
    def full(cls) -> "TrainConfig":
        """The paper's budget: 30k/3k states, the small model, 50k steps of batch 16 (a GPU job)."""
        return dataclasses.replace(
            cls.cpu(), preset="full", data=DataConfig(name="full"), model=WorldModelConfig.preset("small"),
            steps=50_000, tokenizer=TokenizerPhase(steps=20_000), optim=OptimConfig(lr=3e-4),
            eval=EvalConfig(every=2_500, states=1_000), device="cuda", out="outputs/train_worldmodel_full")


PRESETS = {"debug": TrainConfig.debug, "cpu": TrainConfig.cpu, "metaworld": TrainConfig.metaworld,
           "full": TrainConfig.full}


FLAT_NAMES = {
    "loss": "loss.kind", "decoding": "model.transformer.decoding", "grid_conv": "model.transformer.grid_conv",
    "detach_heads": "model.transformer.detach_heads", "reward_head": "model.transformer.reward_head",
    "readout": "model.transformer.readout", "copy_logit": "model.transformer.copy_logit", "data": "data.name",
    "data_dir": "data.dir", "algebra": "data.algebra", "policy": "data.policy", "tokenizer_steps": "tokenizer.steps",
    "decoder_steps": "tokenizer.decoder_steps", "decoder_lr": "tokenizer.decoder_lr", "tokenizer": "tokenizer.init",
    "tokenizer_grid": "model.tokenizer.grid", "tokenizer_norm": "model.tokenizer.encoder_norm",
    "tokenizer_kernel": "model.tokenizer.encoder_kernel", "batch": "optim.batch", "tokenizer_batch": "tokenizer.batch",
    "lr": "optim.lr", "tokenizer_lr": "tokenizer.lr", "warmup": "optim.warmup", "weight_decay": "optim.weight_decay",
    "context_frames": "model.context_frames",
    **{name: f"loss.{name}" for name in ("lambda_ref", "lambda_cyc", "lambda_zero", "lambda_mir", "lambda_reward",
                                         "lambda_pix", "cf_fraction", "cycle_context", "cycle_target", "cf_warmup")},
    "eval_every": "eval.every", "eval_states": "eval.states", "eval_horizon": "eval.horizon",
    "final_eval_states": "eval.final_states", "grid_states": "eval.grid_states",
}
"""The recipe's flat option names before its config was composed -> their dotted keys (``size``
was the model preset: ``WorldModelConfig.preset(size)``)."""

RETIRED = {"cycle_gate": 0.0, "factored_head": False}
"""Options retired after their studies (the value they ran with when not set)."""


def recorded_options(config: dict) -> dict:
    """The dotted options (:func:`coco_rl.cli.flatten`) of a run's recorded config (``metrics.json``'s
    ``meta.config``, a train state's): a nested or dotted one as it is, a flat one (recorded before the config
    was composed) under the dotted names of :data:`FLAT_NAMES`. A retired option at its default is
    dropped, at another value kept under its old name (so that comparisons show it).

    Examples:
        >>> opts = recorded_options({"loss": "baseline", "size": "small", "tokenizer_grid": 0, "cycle_gate": 0.0})
        >>> opts["loss.kind"], opts["model.transformer.n_layer"], opts["model.tokenizer.grid"], "cycle_gate" in opts
        ('baseline', 6, 8, False)
    """
    if isinstance(config.get("model"), dict) or any("." in key for key in config):  # nested, or dotted already
        return flatten_dict(config)
    model = WorldModelConfig.preset(config.get("size", "tiny"))
    out = {f"model.{k}": v for k, v in flatten(model).items() if k != "context_frames"}
    out["model.transformer.max_frames"] = config.get("context_frames", 1) + config.get("horizon", 1)  # DERIVED
    for old, value in config.items():
        if old == "size" or (old in RETIRED and value == RETIRED[old]):
            continue
        if old == "tokenizer_grid" and value == 0:  # 0 was the preset's grid
            value = model.tokenizer.grid
        out[FLAT_NAMES.get(old, old)] = value
    return out


def parse_overrides(argv: Sequence[str]) -> TrainConfig:
    """``["key=value", ...]`` -> :class:`TrainConfig`; ``preset=`` (default ``cpu``) is applied first."""
    return parse(argv, PRESETS, default="cpu", fixed=DERIVED)

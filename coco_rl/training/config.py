"""Configuration of ``recipes/train_worldmodel.py``: a typed dataclass, presets, and
TorchRL-recipe-style ``key=value`` overrides.

Examples:
    >>> from coco_rl.training.config import TrainConfig, parse_overrides
    >>> cfg = parse_overrides(["preset=debug", "loss=msc2", "steps=20", "resume=true"])
    >>> cfg.loss, cfg.steps, cfg.resume, cfg.batch
    ('msc2', 20, True, 8)
    >>> parse_overrides(["colour=red"])
    Traceback (most recent call last):
    ...
    ValueError: unknown option 'colour'; options are: ...
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Sequence

__all__ = ["TrainConfig", "parse_overrides", "PRESETS", "METAWORLD_COLLECTION"]

METAWORLD_COLLECTION = {"episodes_per_task": 50, "test_episodes_per_task": 2, "noise": 0.1, "action_repeat": 4,
                        "explore": 0.5, "seed": 0}
"""``data=metaworld``: the ``collect_metaworld`` options of ``<data_dir>/metaworld_explore50`` (the 6 paper
tasks, 50 train, 2 test and 2 val episodes each, the noisy expert with half its steps uniform random, 4 simulator
steps per recorded step), the collection of issue 11's MetaWorld studies:
``python -m coco_rl.data.metaworld --root data/metaworld_explore50 --episodes 50 --action-repeat 4 --explore 0.5``."""


@dataclass
class TrainConfig:
    """Everything the main job needs; ``preset`` picks the defaults the other keys override."""

    preset: str = "cpu"
    """``debug`` (seconds, smoke tests), ``cpu`` (the default: <= 15 min on 2 cores), ``full`` (the paper's sizes, GPU)."""
    loss: str = "coco"
    """``baseline`` | ``msc2`` | ``asc2`` | ``coco``."""
    size: str = "tiny"
    """World-model size preset: ``tiny`` | ``small`` | ``medium`` | ``ivideogpt``."""
    decoding: str = "frame"
    """``frame``: a whole future frame per transformer pass (the default); ``token``: one token per pass (iVideoGPT's layout)."""
    grid_conv: bool = True
    """Frame decoding: a 3x3 depthwise convolution over each frame's token grid in every MLP."""
    factored_head: bool = False
    """The token head predicts each FSQ digit of a code (sum(levels) logits) instead of every code (prod(levels))."""
    detach_heads: bool = False
    """The reward and termination heads train on stop-gradient trunk features (their losses cannot crowd the dynamics out of the clipped step)."""
    reward_head: str = "linear"
    """``linear`` (on the frame's mean hidden state) or ``slots`` (an MLP over every slot's state: rewards that depend on positions)."""
    readout: str = "argmax"
    """Greedy decoding's code per slot: ``argmax`` or ``mean`` (each FSQ digit's expectation, rounded; pairs with ``lambda_pix``)."""
    copy_logit: float = 0.0
    """Frame decoding: starting value of a learned bonus on each slot's current-token logit (0: none; see docs/world_model.md)."""
    data: str = "small"
    """Mini-SSMB size (``tiny`` | ``small`` | ``full`` = 30k/3k), ``metaworld`` (the library's MetaWorld collection, ``METAWORLD_COLLECTION``) or the path of a dataset (Mini-SSMB or trajectories)."""
    data_dir: str = "data"
    """Where generated datasets live (``<data_dir>/mini_ssmb_<data>``, ``<data_dir>/metaworld_explore50``)."""
    algebra: str = "auto"
    """Action algebra (``minigrid``, ``metaworld``, ``bair``, ``robonet``); ``auto`` reads it from the dataset."""
    policy: str = "state"
    """Behaviour policy when the dataset is generated (``state`` is the biased default)."""
    out: str = "outputs/train_worldmodel"
    """Output folder: checkpoint, metrics, plots, frame grid, resumable state."""
    steps: int = 2000
    """World-model optimisation steps."""
    tokenizer_steps: int = 800
    """Tokenizer optimisation steps (skipped when ``out`` already holds a trained tokenizer)."""
    decoder_steps: int = 0
    """Steps refining the decoder on the frozen encoder's codes after the tokenizer phase (``coco_rl.training.decoder``; only when this run trains its tokenizer): sharper frames, the same codes."""
    decoder_lr: float = 1e-3
    """Peak learning rate of the decoder refinement."""
    tokenizer: str = ""
    """Path of a trained tokenizer checkpoint to reuse instead of training one."""
    tokenizer_grid: int = 0
    """Token grid side (0: the size preset's 8x8 = 64 tokens per frame; 16 draws an arm in 4x4-pixel patches, 4x the tokens)."""
    tokenizer_norm: str = "group"
    """Tokenizer encoder normalisation: ``group`` (GroupNorm, frame-wide statistics) or ``channel`` (per position: tokens of unchanged patches stay put)."""
    tokenizer_kernel: int = 3
    """Kernel of the tokenizer encoder's residual convolutions: 3, or 1 (per patch: with ``tokenizer_norm=channel`` a static patch keeps its token)."""
    batch: int = 16
    """Clips per world-model step (per process)."""
    tokenizer_batch: int = 64
    """Frames per tokenizer step (per process)."""
    lr: float = 1e-3
    """Peak world-model learning rate (linear warm-up, cosine decay)."""
    tokenizer_lr: float = 2e-3
    """Peak tokenizer learning rate."""
    warmup: int = 100
    """Warm-up steps of both schedules."""
    weight_decay: float = 0.01
    horizon: int = 1
    """K: future steps per training window (the paper trains on two-frame clips: K = 1)."""
    context_frames: int = 1
    lambda_ref: float = 1.0
    lambda_cyc: float = 0.0
    """Weight of the cycle term: 0 by default (it slows the turns; docs/training.md), 1 is the paper's MSC2 / CoCo."""
    lambda_zero: float = 1.0
    lambda_mir: float = 0.1
    lambda_reward: float = 1.0
    """Weight of the reward head's MSE (raw rewards: MetaWorld's reach 40 a step at action repeat 4, and the clipped gradient then goes to the reward; see docs/evaluation.md)."""
    lambda_pix: float = 0.0
    """Weight of the decoded-pixel loss: the softmax's expected FSQ code, decoded, against the decoded target (0: off; an ordinal signal for near-miss codes)."""
    cf_fraction: float = 0.25
    """Share of each batch that also gets the counterfactual branches (1: all; less is faster)."""
    cycle_context: str = "rollout"
    """Start of the inverse rollout: ``rollout`` (the model's own greedy endpoint, the paper) or ``true`` (the real frame)."""
    cycle_target: str = "start"
    """What the inverse rollout is trained toward: ``start`` (``Z_t`` only, the paper's ``d(S~_t, S_t)``) or ``all`` (every reversed frame)."""
    cycle_gate: float = 0.0
    """Keep a clip's cycle term only where the greedy reference rollout reaches this token accuracy (0: always, the paper)."""
    cf_warmup: int = 0
    """Steps over which the counterfactual weights ramp linearly from 0 to their value (0: no ramp)."""
    init: str = ""
    """Checkpoint to start from (tokenizer and transformer weights): fine-tune a pretrained model, as the paper does."""
    eval_every: int = 300
    """Steps between controllability evaluations on ``eval_states`` val states (the curves; the final evaluation alone scores test)."""
    eval_states: int = 300
    eval_horizon: int = 0
    """Rollout steps of the delta-form evaluation on trajectory datasets (0: ``horizon``)."""
    final_eval_states: int = 0
    """Test states of the final evaluation (0: the whole split)."""
    grid_states: int = 6
    """Test states shown in the frame grid."""
    seed: int = 0
    device: str = "cpu"
    resume: bool = False
    """Continue from ``<out>/train_state`` after an interruption."""
    save_every: int = 0
    """Steps between saves of ``<out>/train_state`` besides those at each evaluation (0: none), so that a run without curves can resume."""
    progress: bool = True
    """tqdm progress bars."""

    @classmethod
    def debug(cls) -> "TrainConfig":
        """Seconds on a CPU: the smoke test of every code path."""
        return cls(preset="debug", data="tiny", steps=12, tokenizer_steps=10, batch=8, tokenizer_batch=16,
                   warmup=2, eval_every=6, eval_states=24, final_eval_states=48, grid_states=3,
                   out="outputs/train_worldmodel_debug")

    @classmethod
    def cpu(cls) -> "TrainConfig":
        """The default: a small Mini-SSMB and the tiny model, well inside 15 minutes on 2 cores."""
        return cls()

    @classmethod
    def metaworld(cls) -> "TrainConfig":
        """Issue 11's MetaWorld recipe (docs/evaluation.md, "MetaWorld in brief"): the library's
        MetaWorld collection with half its steps random (``data=metaworld``, collected when
        missing), the per-patch tokenizer and a decoder refined on its codes, two context frames,
        two-step windows, the heads detached, the copy logit, the mean readout; 7,000 steps,
        about an hour from nothing on 2 CPU cores. The plain loss: CoCo (``loss=coco``, its zero
        term only here) tied it over 3 seeds and takes 1.2-1.5x the time."""
        return cls(preset="metaworld", data="metaworld", loss="baseline", lambda_mir=0.0, steps=7000,
                   tokenizer_steps=2000, decoder_steps=2000, tokenizer_norm="channel", tokenizer_kernel=1,
                   copy_logit=6.0, detach_heads=True, context_frames=2, horizon=2, eval_horizon=4,
                   eval_every=0, readout="mean", out="outputs/train_worldmodel_metaworld")

    @classmethod
    def full(cls) -> "TrainConfig":
        """The paper's budget: 30k/3k states, 50k steps of batch 16 (a GPU job)."""
        return cls(preset="full", data="full", size="small", steps=50_000, tokenizer_steps=20_000, lr=3e-4,
                   eval_every=2_500, eval_states=1_000, device="cuda", out="outputs/train_worldmodel_full")


PRESETS = {"debug": TrainConfig.debug, "cpu": TrainConfig.cpu, "metaworld": TrainConfig.metaworld,
           "full": TrainConfig.full}


def _convert(name: str, raw: str, kind) -> object:
    if kind is bool:
        low = raw.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"option {name}={raw!r}: expected true or false")
    try:
        return kind(raw)
    except ValueError:
        raise ValueError(f"option {name}={raw!r}: expected {kind.__name__}") from None


def split_pairs(argv: Sequence[str]) -> list[tuple[str, str]]:
    """``["key=value", ...]`` -> ``[(key, value), ...]`` (``--key`` and dashes tolerated)."""
    pairs = []
    for arg in argv:
        if "=" not in arg:
            raise ValueError(f"arguments are key=value, got {arg!r}")
        key, value = arg.split("=", 1)
        pairs.append((key.strip().lstrip("-").replace("-", "_"), value.strip()))
    return pairs


def apply_overrides(cfg, pairs: Sequence[tuple[str, str]], skip: tuple[str, ...] = ()):
    """Set the dataclass ``cfg``'s fields from ``(key, value)`` strings, typed by its annotations."""
    hints = typing.get_type_hints(type(cfg))
    names = [f.name for f in dataclasses.fields(cfg)]
    for key, value in pairs:
        if key in skip:
            continue
        if key not in names:
            raise ValueError(f"unknown option {key!r}; options are: {', '.join(names)}")
        setattr(cfg, key, _convert(key, value, hints[key]))
    return cfg


def preset_config(pairs: Sequence[tuple[str, str]], presets: dict, default: str = "cpu"):
    """The config of the ``preset=`` among ``pairs`` (``default`` without one), built by
    ``presets[name]()``; an unknown name is an error listing the presets."""
    preset = dict(pairs).get("preset", default)
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; presets are {sorted(presets)}")
    return presets[preset]()


def parse_overrides(argv: Sequence[str]) -> TrainConfig:
    """``["key=value", ...]`` -> :class:`TrainConfig`; ``preset=`` is applied first."""
    pairs = split_pairs(argv)
    cfg = apply_overrides(preset_config(pairs, PRESETS), pairs, skip=("preset",))
    if cfg.loss not in ("baseline", "msc2", "asc2", "coco"):
        raise ValueError(f"loss={cfg.loss!r}: choose baseline, msc2, asc2 or coco")
    if cfg.decoder_steps < 0:
        raise ValueError(f"decoder_steps={cfg.decoder_steps}: a number of steps >= 0")
    if cfg.save_every < 0:
        raise ValueError(f"save_every={cfg.save_every}: a number of steps >= 0 (0: save at evaluations only)")
    return cfg

"""MBPO with the world model: the model learns from the real replay buffer, imagines short
rollouts from real observations under the actor, and the actor learns from both.

:class:`WorldModelLearner` holds a :class:`~coco_rl.models.CoCoWorldModel`, its losses
and optimisers, and three samplers over the real storage (TorchRL replay buffers):
``[B, C - 1 + H]`` ``SliceSampler`` clips for the transformer (``PredictionLoss`` for
``loss.kind="baseline"``, ``CoCoLoss`` for ``"coco"``),
uniform frames for the tokenizer (``TokenizerLoss``), and slices ending at imagination
start states. The reward head is trained with MSE on ``symlog(reward)`` (an agent step's
reward reaches 2 x 10 + 10 here: two simulator steps and the success bonus); imagined
rewards are ``symexp`` of its prediction, clamped to the symlog range of the rewards it
was trained on.

Imagination (:meth:`WorldModelLearner.imagine`): ``rollouts`` real slices of
``max(frame_stack, C)`` transitions are drawn; their last ``C`` frames are the world
model's context (``CoCoWorldModelEnv.context``) and their last ``frame_stack`` frames the
first observation stack. TorchRL's ``env.rollout`` then runs ``H`` steps of
``CoCoWorldModelEnv`` under the agent's noisy policy (exploration type ``RANDOM``). The
policy's stack of imagined frames comes from :class:`~coco_rl.rl.env.HistoryStack` on the
model env: each step drops the oldest frame and appends the imagined one, so the first
stacks hold real frames and the later ones imagined frames, and the actor sees in
imagination what it sees in the real env. Each rollout is written to the imagined
storage as one episode in the data contract, preceded by the ``frame_stack - 1`` real
transitions before its start (their frames fill the stacks; the
:class:`~coco_rl.rl.replay.NStepFrameStack` batches start at the first imagined step),
and truncated at its last step (the model env never terminates: MetaWorld does not).

Examples:
    >>> import torch
    >>> from coco_rl.rl import DrQV2Agent, DrQV2Config, MBPOConfig, WorldModelLearner
    >>> from coco_rl.rl.replay import EpisodeWriter, make_storage, toy_episode
    >>> from torchrl.data import Bounded
    >>> real = make_storage(100)
    >>> _ = EpisodeWriter(real).add_episodes(toy_episode(8, batch=2, size=64))
    >>> cfg = MBPOConfig.debug()
    >>> learner = WorldModelLearner(real, cfg, frame_stack=3, seed=0)
    >>> sorted(k for k in learner.update_transformer() if k.startswith("loss_"))   # CoCo: its zero term (no mirror here)
    ['loss_ref', 'loss_reward', 'loss_termination', 'loss_zero']
    >>> sorted(learner.update_tokenizer())
    ['loss_l1', 'loss_mse', 'loss_tile', 'psnr']
    >>> agent = DrQV2Agent(Bounded(-1.0, 1.0, (4,)), (3, 64, 64), DrQV2Config.debug(), seed=0)
    >>> from coco_rl.rl.mbpo import IMAGINED_KEYS
    >>> imagined = EpisodeWriter(make_storage(100), keys=IMAGINED_KEYS)
    >>> learner.imagine(agent.policy, imagined)       # rollouts x (frame_stack - 1 + horizon) transitions
    10
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ExplorationType, TransformedEnv, set_exploration_type

from ..cli import flatten, set_options
from ..envs.world_model_env import CoCoWorldModelEnv
from ..models import CoCoWorldModel, WorldModelConfig, load_checkpoint
from ..objectives import LossConfig, TokenizerLoss, make_loss
from ..optim import TokenizerUpdater, WorldModelUpdater
from .env import PIXELS, STACK, HistoryStack
from .replay import EpisodeWriter, frame_buffer, slice_buffer

__all__ = ["MBPOConfig", "WorldModelLearner", "world_model_config", "IMAGINED_KEYS", "symlog", "symexp", "DERIVED",
           "FLAT_NAMES"]

WORLD_MODELS = ("baseline", "coco")
_SYNCED_NAMES = ("vocab_size", "code_levels", "tokens_per_frame", "action_dim", "discrete")
DERIVED = {"model.algebra": "MBPO's world model takes MetaWorld's actions",
           "model.transformer.max_frames": "the run sets it to model.context_frames + train_horizon",
           **{f"model.transformer.{name}": "WorldModelConfig syncs it from model.tokenizer and the action algebra"
              for name in _SYNCED_NAMES}}
"""Model fields (under ``mbpo.``) that other options determine: setting one is an error that says which."""
_SYNCED = tuple(f"transformer.{name}" for name in _SYNCED_NAMES)  # a difference there shows in what they follow


def _cli_value(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
IMAGINED_KEYS = (PIXELS, "action", ("next", PIXELS), ("next", "reward"), ("next", "done"), ("next", "terminated"),
                 ("next", "truncated"))
"""What an imagined transition stores: the data contract."""
_CLIP_KEYS = (PIXELS, "action", ("next", PIXELS), ("next", "reward"), ("next", "terminated"))


def symlog(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) * log(1 + |x|)``."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`symlog`.

    Examples:
        >>> x = torch.tensor([-20.0, -1.0, 0.0, 0.5, 20.0])
        >>> torch.allclose(symexp(symlog(x)), x)
        True
    """
    return torch.sign(x) * torch.expm1(x.abs())


def _mbpo_model(size: str = "tiny") -> WorldModelConfig:
    """MBPO's world model: the heads on stop-gradient features (the reward MSE's gradient would
    otherwise take most of each clipped update from the dynamics; docs/rl.md) and the slot
    reward head (MetaWorld's reward depends on positions)."""
    model = WorldModelConfig.preset(size, algebra="metaworld")
    model.transformer.detach_heads, model.transformer.reward_head = True, "slots"
    return model


def _mbpo_loss() -> LossConfig:
    """MBPO's CoCo: its zero term on a quarter of each clip batch, no cycle (as the main job:
    docs/training.md) and no mirror (the mirrored corner view is no scene MetaWorld renders, and
    the term cost CoCo its branch score on the library's MetaWorld collection: docs/studies/metaworld_context_frames.md)."""
    return LossConfig(lambda_cyc=0.0, lambda_mir=0.0, cf_fraction=0.25)


@dataclass
class MBPOConfig:
    """The world model and its schedule in MBPO (the presets: iVideoGPT's MBPO on MetaWorld)."""

    model: WorldModelConfig = field(default_factory=lambda: WorldModelConfig(algebra="metaworld"))
    """The world model (what its checkpoint stores); ``DERIVED`` lists the fields the run sets."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Its objective: ``loss.kind`` ``baseline`` (teacher-forced cross-entropy, ``PredictionLoss``) or
    ``coco`` (``CoCoLoss``), and the weights."""
    init: str = ""
    """A world-model checkpoint to start from, e.g. one trained by ``recipes/train_worldmodel.py`` on
    MetaWorld demonstrations; ``model`` must be its config (the error names the options that differ)."""
    horizon: int = 10
    """Imagined steps per rollout; the world model trains on clips of ``model.context_frames + horizon``
    frames (``model.context_frames + clip_horizon`` when that is set)."""
    clip_horizon: int = 0
    """Future frames per training clip and in the world model's window (0: ``horizon``). Shorter
    clips make each transformer update cheaper (attention over fewer frames); imagination still
    runs ``horizon`` steps, the window dropping its oldest frame once full."""
    pretrain_updates: int = 1_000
    """World-model updates (tokenizer and transformer each) once the seed frames are in."""
    rollout_every: int = 200
    """Frames between imagination rounds."""
    rollouts: int = 32
    """Imagined rollouts per round, each from a real observation."""
    transformer_every: int = 10
    """Frames between transformer updates after the pretraining."""
    tokenizer_every: int = 40
    """Frames between tokenizer updates after the pretraining."""
    batch: int = 16
    """Clips per transformer update."""
    tokenizer_batch: int = 64
    """Frames per tokenizer update."""
    lr: float = 3e-4
    """AdamW learning rate of the transformer."""
    tokenizer_lr: float = 1e-3
    """AdamW learning rate of the tokenizer."""
    weight_decay: float = 0.01
    """Transformer weight decay (not on norms, biases or embeddings)."""
    imagined_fraction: float = 0.5
    """Share of each agent batch drawn from imagined transitions (once there are any)."""
    imagined_capacity: int = 200_000
    """Imagined transitions kept (the oldest are overwritten)."""
    temperature: float = 1.0
    """Sampling temperature of imagination (0: greedy)."""
    top_k: int = 100
    """Sample among the ``top_k`` most likely tokens (0: all)."""

    def __post_init__(self):
        if self.loss.kind not in WORLD_MODELS:
            raise ValueError(f"mbpo.loss.kind={self.loss.kind!r}: choose one of {WORLD_MODELS}")
        for name in ("horizon", "rollout_every", "rollouts", "transformer_every", "tokenizer_every",
                     "batch", "tokenizer_batch", "imagined_capacity"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"mbpo.{name} must be >= 1, got {getattr(self, name)}")
        if self.clip_horizon < 0:
            raise ValueError(f"mbpo.clip_horizon must be >= 0 (0: horizon), got {self.clip_horizon}")
        if not 0.0 <= self.imagined_fraction < 1.0:
            raise ValueError(f"mbpo.imagined_fraction must be in [0, 1), got {self.imagined_fraction}")
        if self.pretrain_updates < 0 or self.temperature < 0 or self.top_k < 0:
            raise ValueError("mbpo.pretrain_updates, mbpo.temperature and mbpo.top_k must be >= 0")
        self.sync()

    def sync(self) -> None:
        """Set the model fields the run determines (``DERIVED``): MetaWorld's actions, a window of
        ``model.context_frames + train_horizon`` frames."""
        if (self.model.algebra, self.model.transformer.max_frames) != ("metaworld", self.window):
            self.model = set_options(self.model, {"algebra": "metaworld", "transformer.max_frames": self.window})

    @property
    def window(self) -> int:
        """Frames in the world model's window: ``model.context_frames + train_horizon``."""
        return self.model.context_frames + self.train_horizon

    @property
    def train_horizon(self) -> int:
        """Future frames per training clip: ``clip_horizon``, or ``horizon`` when it is 0."""
        return self.clip_horizon or self.horizon

    @classmethod
    def paper(cls) -> "MBPOConfig":
        """iVideoGPT's schedule with the iVideoGPT-sized transformer (a GPU job)."""
        return cls(model=_mbpo_model("ivideogpt"), loss=_mbpo_loss())

    @classmethod
    def cpu(cls) -> "MBPOConfig":
        """The peers' schedule, scaled to 2 CPU cores: the tiny model, fewer pretraining updates, clips of 3
        transitions (a transformer update costs 0.22x the 10-transition clip's; ``experiments/mbpo_update_cost.py``)."""
        return cls(model=_mbpo_model(), loss=_mbpo_loss(), pretrain_updates=300, rollouts=16, batch=8,
                   tokenizer_batch=32, clip_horizon=3)

    @classmethod
    def debug(cls) -> "MBPOConfig":
        """Seconds: every code path."""
        return cls(model=_mbpo_model(), loss=_mbpo_loss(), horizon=3, pretrain_updates=2, rollout_every=10, rollouts=2,
                   transformer_every=4, tokenizer_every=8, batch=2, tokenizer_batch=4, imagined_capacity=1_000, top_k=10)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "MBPOConfig":
        """The config a run's saved ``mbpo`` entry describes: nested as :meth:`to_dict` writes it, or
        flat with the names of before the config was composed (``wm_size``, ``wm_batch``,
        ``world_model``, ``lambda_zero``, ...; :data:`FLAT_NAMES`)."""
        if "model" not in data:
            return _from_flat(data)
        known = {f.name for f in dataclasses.fields(cls)}
        nested = {k: v for k, v in data.items() if k in known}
        return cls(**{**nested, "model": WorldModelConfig.from_dict(nested["model"]), "loss": LossConfig(**nested["loss"])})


FLAT_NAMES = {"world_model": "loss.kind", "wm_init": "init", "wm_batch": "batch", "wm_lr": "lr",
              "context_frames": "model.context_frames", "tokenizer_norm": "model.tokenizer.encoder_norm",
              "tokenizer_kernel": "model.tokenizer.encoder_kernel", "copy_logit": "model.transformer.copy_logit",
              "detach_heads": "model.transformer.detach_heads", "reward_head": "model.transformer.reward_head",
              **{k: f"loss.{k}" for k in ("lambda_zero", "lambda_mir", "lambda_cyc", "cf_fraction")}}
"""MBPO's flat option names before its config was composed -> their keys under ``mbpo.`` now
(``wm_size`` was the model preset, ``WorldModelConfig.preset(wm_size)``)."""

# the flat MBPOConfig's last defaults where they differ from the nested one's (a saved run's
# missing option reads as its default, as the runner compared configs before)
_FLAT_DEFAULTS = {"wm_size": "tiny", "lambda_zero": 1.0, "lambda_mir": 0.0, "lambda_cyc": 0.0, "cf_fraction": 0.25,
                  "detach_heads": True, "reward_head": "slots"}


def _from_flat(data: dict) -> MBPOConfig:
    data = {**_FLAT_DEFAULTS, **data}
    cfg = MBPOConfig(model=WorldModelConfig.preset(data.pop("wm_size"), algebra="metaworld"))
    known = {f.name for f in dataclasses.fields(MBPOConfig)}
    return set_options(cfg, {FLAT_NAMES.get(k, k): v for k, v in data.items() if k in FLAT_NAMES or k in known})


def world_model_config(cfg: MBPOConfig) -> WorldModelConfig:
    """The world model an MBPO run with ``cfg`` trains: ``cfg.model`` (MetaWorld actions, a
    window of ``model.context_frames + train_horizon`` frames), a copy.

    Examples:
        >>> from coco_rl.rl.mbpo import MBPOConfig, world_model_config
        >>> c = world_model_config(MBPOConfig.cpu())
        >>> c.context_frames, c.transformer.max_frames  # 1 real frame + clip_horizon 3
        (1, 4)
        >>> c.transformer.detach_heads, c.transformer.reward_head
        (True, 'slots')
    """
    return set_options(cfg.model, {})


def model_weights(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The world model's own weights in the ``world_model.safetensors`` of an RL state written
    before the train-state format (its ``model.`` entries, the prefix dropped): what
    ``CoCoWorldModel.load_state_dict`` takes."""
    return {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")}


def _scalars(td: TensorDictBase) -> dict[str, torch.Tensor]:
    return {k: v.detach() for k, v in td.items() if torch.is_tensor(v) and v.numel() == 1}


@contextlib.contextmanager
def _training(model: torch.nn.Module, part: torch.nn.Module):
    """``part`` in train mode for the block, ``model`` back in eval mode after it (imagination's)."""
    part.train()
    try:
        yield
    finally:
        model.eval()


class WorldModelLearner:
    """The MBPO world model: training on the real storage, imagination under a policy.

    Args:
        storage: the real transitions (written by an :class:`~coco_rl.rl.replay.EpisodeWriter`).
        config: :class:`MBPOConfig`.
        frame_stack: frames per policy observation (the agent's).
        image_size: frame size (the world model's tokenizer is built for it).
        device: where the world model trains and imagines.
        seed: seeds the initial weights and imagination's sampling.
    """

    def __init__(self, storage, config: MBPOConfig | None = None, *, frame_stack: int = 3, image_size: int = 64,
                 device: torch.device | str | None = None, seed: int | None = None):
        self.config = cfg = config if config is not None else MBPOConfig()
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.frame_stack = int(frame_stack)
        wm_cfg = world_model_config(cfg)
        if wm_cfg.tokenizer.image_size != image_size:
            raise ValueError(f"the world model's tokenizer takes {wm_cfg.tokenizer.image_size}px frames, "
                             f"the env renders {image_size}px: set image_size={wm_cfg.tokenizer.image_size}")
        with torch.random.fork_rng() if seed is not None else contextlib.nullcontext():
            if seed is not None:
                torch.manual_seed(seed)
            self.model = CoCoWorldModel(wm_cfg, device=self.device)
        if cfg.init:
            self._load_init(cfg.init)
        self.transformer_updater = WorldModelUpdater(self.model, make_loss(cfg.loss, self.model, cfg.train_horizon),
                                                     lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.tokenizer_updater = TokenizerUpdater(TokenizerLoss(self.model.tokenizer), lr=cfg.tokenizer_lr)
        self.clips = slice_buffer(storage, cfg.batch, cfg.model.context_frames - 1 + cfg.train_horizon)
        self.frame_samples = frame_buffer(storage, cfg.tokenizer_batch)
        self.start_len = max(self.frame_stack, cfg.model.context_frames)
        self.starts = slice_buffer(storage, cfg.rollouts, self.start_len)
        self.model_env = CoCoWorldModelEnv(self.model, device=self.device, temperature=cfg.temperature,
                                           top_k=cfg.top_k or None, terminate=False)
        if seed is not None:
            self.model_env.set_seed(seed)
        self.env = TransformedEnv(self.model_env, HistoryStack(self.frame_stack))
        self.model.eval()
        # the range of symlog rewards seen in training clips: imagined rewards are clamped to it,
        # so an untrained reward head cannot hand the critic symexp of a large prediction
        self.reward_range = torch.tensor([float("inf"), float("-inf")], device=self.device)

    def _load_init(self, path: str) -> None:
        """Start from the checkpoint ``path``, whose model config must be this run's."""
        init = load_checkpoint(path, device=self.device)
        theirs, ours = flatten(init.config), flatten(self.model.config)
        differ = [k for k in ours if theirs.get(k) != ours[k] and k not in _SYNCED]
        if differ:
            settable = [k for k in differ if f"model.{k}" not in DERIVED]
            detail = ", ".join(f"{k} ({theirs.get(k)!r} there, {ours[k]!r} here)" for k in differ)
            fix = [f"set {' '.join(f'mbpo.model.{k}={_cli_value(theirs[k])}' for k in settable)}"] if settable else []
            if len(settable) < len(differ):
                fix.append("its actions must be metaworld's and its window (max_frames) model.context_frames + "
                           "train_horizon frames")
            raise ValueError(f"mbpo.init={path}: its world model differs from this run's in {detail}; {'; '.join(fix)}")
        self.model.load_state_dict(init.state_dict())

    # ------------------------------------------------------------------ training
    @property
    def updates(self) -> dict[str, int]:
        """The transformer and tokenizer updates done (a resumed run sets them)."""
        return {"transformer": self.transformer_updater.step, "tokenizer": self.tokenizer_updater.step}

    @updates.setter
    def updates(self, counts: dict[str, int]) -> None:
        self.transformer_updater.step, self.tokenizer_updater.step = int(counts["transformer"]), int(counts["tokenizer"])

    def update_transformer(self) -> dict[str, torch.Tensor]:
        """One transformer step on a clip batch (its rewards as ``symlog``); returns the loss
        entries and ``grad_norm`` (detached)."""
        clip = self.clips.sample().select(*_CLIP_KEYS).to(self.device)
        target = symlog(clip.get(("next", "reward")))
        clip.set(("next", "reward"), target)
        self.reward_range = torch.stack([torch.minimum(self.reward_range[0], target.min()),
                                         torch.maximum(self.reward_range[1], target.max())])
        with _training(self.model, self.model.transformer):
            return _scalars(self.transformer_updater.update(clip))

    def update_tokenizer(self) -> dict[str, torch.Tensor]:
        """One tokenizer step on uniformly drawn real frames; returns the loss entries (detached)."""
        pixels = self.frame_samples.sample().get(PIXELS).to(self.device)
        with _training(self.model, self.model.tokenizer):
            return _scalars(self.tokenizer_updater.update(TensorDict({PIXELS: pixels}, batch_size=pixels.shape[:1])))

    # ------------------------------------------------------------------ imagination
    @torch.no_grad()
    def imagine(self, policy, writer: EpisodeWriter) -> int:
        """``rollouts`` imagined rollouts of ``horizon`` steps under ``policy`` (its noise on),
        each from a real observation, written to ``writer``; returns the transitions written."""
        cfg, k = self.config, self.frame_stack
        start = self.starts.sample()  # [R, start_len]: real transitions ending at the start state
        frames = start.get(PIXELS).to(self.device)  # frames t - start_len + 1 .. t
        td = self.model_env.context(frames[:, self.start_len - cfg.model.context_frames :])
        td.set(STACK, frames[:, self.start_len - k :].flatten(1, 2))
        with set_exploration_type(ExplorationType.RANDOM):
            roll = self.env.rollout(cfg.horizon, policy, tensordict=td, auto_reset=False, break_when_any_done=False)
        terminated = roll.get(("next", "terminated"))
        truncated = torch.zeros_like(terminated)
        truncated[:, -1] = True
        imagined = TensorDict({
            PIXELS: roll.get(PIXELS), "action": roll.get("action"),
            "next": TensorDict({PIXELS: roll.get(("next", PIXELS)), "reward": self.imagined_reward(roll.get(("next", "reward"))),
                                "terminated": terminated, "truncated": truncated, "done": terminated | truncated},
                               batch_size=roll.shape),
        }, batch_size=roll.shape).to("cpu")
        prefix = start[:, self.start_len - k : self.start_len - 1].select(*IMAGINED_KEYS).to("cpu")
        episodes = torch.cat([prefix, imagined], 1) if k > 1 else imagined
        return writer.add_episodes(episodes)

    def imagined_reward(self, predicted: torch.Tensor) -> torch.Tensor:
        """``symexp`` of the reward head's symlog prediction, clamped to the symlog range of
        the rewards the head was trained on (unclamped before any training)."""
        if bool(torch.isfinite(self.reward_range).all()):  # once per imagination round
            predicted = predicted.clamp(self.reward_range[0], self.reward_range[1])
        return symexp(predicted)

    # ------------------------------------------------------------------ state
    def extra_state(self) -> dict[str, torch.Tensor]:
        """The learner's tensors beside the model's weights and the optimisers' state."""
        return {"reward_range": self.reward_range.clone()}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        self.reward_range = state["reward_range"].to(self.device)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"transformer": self.transformer_updater.optimizer, "tokenizer": self.tokenizer_updater.optimizer}

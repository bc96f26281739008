"""MBPO with the world model: the model learns from the real replay buffer, imagines short
rollouts from real observations under the actor, and the actor learns from both.

:class:`WorldModelLearner` holds a :class:`~coco_rl.models.CoCoWorldModel`, its losses
and optimisers, and three samplers over the real storage (TorchRL replay buffers):
``[B, C - 1 + H]`` ``SliceSampler`` clips for the transformer (``PredictionLoss`` for
``world_model="baseline"``, ``CoCoLoss`` with the main job's objective for ``"coco"``),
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
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ExplorationType, TransformedEnv, set_exploration_type

from ..envs.world_model_env import CoCoWorldModelEnv
from ..models import CoCoWorldModel, WorldModelConfig, load_checkpoint
from ..models.tokenizer import ENCODER_KERNELS, ENCODER_NORMS
from ..models.world_model import PRESETS as WM_SIZES
from ..objectives import TokenizerLoss, make_loss
from ..optim import TokenizerUpdater, WorldModelUpdater
from .env import PIXELS, STACK, HistoryStack
from .replay import EpisodeWriter, frame_buffer, slice_buffer

__all__ = ["MBPOConfig", "WorldModelLearner", "world_model_config", "IMAGINED_KEYS", "symlog", "symexp"]

WORLD_MODELS = ("baseline", "coco")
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


@dataclass
class MBPOConfig:
    """The world model and its schedule in MBPO (defaults: iVideoGPT's MBPO on MetaWorld)."""

    world_model: str = "coco"
    """``baseline`` (teacher-forced cross-entropy, ``PredictionLoss``) or ``coco`` (``CoCoLoss``, the main job's objective)."""
    wm_size: str = "tiny"
    """World-model size preset (``tiny``, ``small``, ``medium``, ``ivideogpt``)."""
    wm_init: str = ""
    """A world-model checkpoint to start from (e.g. trained with ``torchrun recipes/train_worldmodel.py`` on
    MetaWorld demonstrations; its config must be this one's: size, ``metaworld`` actions, context, horizon)."""
    context_frames: int = 1
    """Real frames the world model conditions on."""
    horizon: int = 10
    """Imagined steps per rollout; the world model trains on clips of ``context_frames + horizon`` frames
    (``context_frames + clip_horizon`` when that is set)."""
    clip_horizon: int = 0
    """Future frames per training clip and in the world model's window (0: ``horizon``). Shorter
    clips make each transformer update cheaper (attention over fewer frames); imagination still
    runs ``horizon`` steps, the window dropping its oldest frame once full."""
    tokenizer_norm: str = "group"
    """The tokenizer encoder's normalisation: ``"group"`` or ``"channel"`` (per position; with
    ``tokenizer_kernel=1`` the per-patch tokenizer of the main job's MetaWorld recipe)."""
    tokenizer_kernel: int = 3
    """The tokenizer encoder's residual convolution kernel: 3, or 1 (a token changes only where its own patch does)."""
    copy_logit: float = 0.0
    """The starting bonus on the logit of each slot's current token (0: none; the MetaWorld recipe's is 6)."""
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
    wm_batch: int = 16
    """Clips per transformer update."""
    tokenizer_batch: int = 64
    """Frames per tokenizer update."""
    wm_lr: float = 3e-4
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
    lambda_zero: float = 1.0
    """CoCo: weight of the zero-action term."""
    lambda_mir: float = 0.0
    """CoCo: weight of the mirror term (0: off; the mirrored corner view is no scene MetaWorld renders, and the
    term cost CoCo its branch score on the library's MetaWorld collection: docs/evaluation.md, term by term)."""
    lambda_cyc: float = 0.0
    """CoCo: weight of the cycle term (0, as the main job: docs/training.md)."""
    cf_fraction: float = 0.25
    """CoCo: share of each clip batch that gets the counterfactual branches."""
    detach_heads: bool = True
    """The reward and termination heads train on stop-gradient trunk features: the reward MSE's
    gradient would otherwise take most of each clipped update from the dynamics (false: the
    runs before this option; docs/rl.md)."""
    reward_head: str = "slots"
    """The world model's reward head: ``"slots"`` (an MLP over every slot's state) or ``"linear"``
    (on the frame's mean state, the runs before this option)."""

    def __post_init__(self):
        if self.world_model not in WORLD_MODELS:
            raise ValueError(f"world_model={self.world_model!r}: choose one of {WORLD_MODELS}")
        if self.wm_size not in WM_SIZES:
            raise ValueError(f"wm_size={self.wm_size!r}: choose one of {WM_SIZES}")
        for name in ("context_frames", "horizon", "rollout_every", "rollouts", "transformer_every", "tokenizer_every",
                     "wm_batch", "tokenizer_batch", "imagined_capacity"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        # checked here too, so that the error names MBPO's option rather than the tokenizer's field
        if self.tokenizer_norm not in ENCODER_NORMS:
            raise ValueError(f"tokenizer_norm={self.tokenizer_norm!r}: choose 'group' or 'channel'")
        if self.tokenizer_kernel not in ENCODER_KERNELS:
            raise ValueError(f"tokenizer_kernel must be 1 or 3, got {self.tokenizer_kernel}")
        if self.clip_horizon < 0:
            raise ValueError(f"clip_horizon must be >= 0 (0: horizon), got {self.clip_horizon}")
        if not 0.0 <= self.imagined_fraction < 1.0:
            raise ValueError(f"imagined_fraction must be in [0, 1), got {self.imagined_fraction}")
        if self.pretrain_updates < 0 or self.temperature < 0 or self.top_k < 0:
            raise ValueError("pretrain_updates, temperature and top_k must be >= 0")

    @classmethod
    def paper(cls) -> "MBPOConfig":
        """iVideoGPT's schedule with the iVideoGPT-sized transformer (a GPU job)."""
        return cls(wm_size="ivideogpt")

    @classmethod
    def cpu(cls) -> "MBPOConfig":
        """The peers' schedule, scaled to 2 CPU cores: the tiny model, fewer pretraining updates, clips of 3
        transitions (a transformer update costs 0.22x the 10-transition clip's; ``experiments/mbpo_update_cost.py``)."""
        return cls(pretrain_updates=300, rollouts=16, wm_batch=8, tokenizer_batch=32, clip_horizon=3)

    @classmethod
    def debug(cls) -> "MBPOConfig":
        """Seconds: every code path."""
        return cls(horizon=3, pretrain_updates=2, rollout_every=10, rollouts=2, transformer_every=4, tokenizer_every=8,
                   wm_batch=2, tokenizer_batch=4, imagined_capacity=1_000, top_k=10)

    @property
    def train_horizon(self) -> int:
        """Future frames per training clip: ``clip_horizon``, or ``horizon`` when it is 0."""
        return self.clip_horizon or self.horizon

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def loss_options(self) -> dict:
        if self.world_model == "baseline":
            return {}
        return {"lambda_zero": self.lambda_zero, "lambda_mir": self.lambda_mir, "lambda_cyc": self.lambda_cyc,
                "cf_fraction": self.cf_fraction}


def world_model_config(cfg: MBPOConfig) -> WorldModelConfig:
    """The world model an MBPO run with ``cfg`` trains: ``wm_size``, MetaWorld actions, a
    window of ``context_frames + train_horizon`` frames.

    Examples:
        >>> from coco_rl.rl.mbpo import MBPOConfig, world_model_config
        >>> c = world_model_config(MBPOConfig.cpu())
        >>> c.context_frames, c.transformer.max_frames  # 1 real frame + clip_horizon 3
        (1, 4)
        >>> c.transformer.detach_heads, c.transformer.reward_head
        (True, 'slots')
    """
    return WorldModelConfig.preset(cfg.wm_size, algebra="metaworld", context_frames=cfg.context_frames,
                                   horizon=cfg.train_horizon, detach_heads=cfg.detach_heads,
                                   reward_head=cfg.reward_head, tokenizer_norm=cfg.tokenizer_norm,
                                   tokenizer_kernel=cfg.tokenizer_kernel, copy_logit=cfg.copy_logit)


def model_weights(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The world model's own weights in a :meth:`WorldModelLearner.state_dict` (its ``model.``
    entries, the prefix dropped): what ``CoCoWorldModel.load_state_dict`` takes."""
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
            raise ValueError(f"the {cfg.wm_size} world model's tokenizer takes {wm_cfg.tokenizer.image_size}px frames, "
                             f"the env renders {image_size}px: set image_size={wm_cfg.tokenizer.image_size}")
        with torch.random.fork_rng() if seed is not None else contextlib.nullcontext():
            if seed is not None:
                torch.manual_seed(seed)
            self.model = CoCoWorldModel(wm_cfg, device=self.device)
        if cfg.wm_init:
            init = load_checkpoint(cfg.wm_init, device=self.device)
            if init.config != self.model.config:
                raise ValueError(f"wm_init={cfg.wm_init}: its world-model config {init.config} differs from this run's "
                                 f"{self.model.config} (wm_size, context_frames, horizon, detach_heads, reward_head, the tokenizer options, copy_logit and the metaworld actions must match)")
            self.model.load_state_dict(init.state_dict())
        self.transformer_updater = WorldModelUpdater(
            self.model, make_loss(cfg.world_model, self.model, cfg.train_horizon, **cfg.loss_options()),
            lr=cfg.wm_lr, weight_decay=cfg.weight_decay)
        self.tokenizer_updater = TokenizerUpdater(TokenizerLoss(self.model.tokenizer), lr=cfg.tokenizer_lr)
        self.clips = slice_buffer(storage, cfg.wm_batch, cfg.context_frames - 1 + cfg.train_horizon)
        self.frame_samples = frame_buffer(storage, cfg.tokenizer_batch)
        self.start_len = max(self.frame_stack, cfg.context_frames)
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
        td = self.model_env.context(frames[:, self.start_len - cfg.context_frames :])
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

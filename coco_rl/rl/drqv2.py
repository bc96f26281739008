"""DrQ-v2 (Yarats et al., 2021) assembled from TorchRL parts.

The networks follow DrQ-v2: a 4-layer convolutional encoder (TorchRL ``ConvNet``: 32
channels, 3x3 kernels, stride 2 then 1, ReLU after each, flattened) shared by actor and
critic; the actor and each critic have a trunk (linear to ``feature_dim`` = 50, LayerNorm,
tanh) and an MLP (TorchRL ``MLP``, two hidden layers of ``hidden_dim`` = 1024, ReLU); the
actor ends in tanh. Frames arrive as uint8 stacks ``[..., 3 K, H, W]`` and are scaled to
``x / 255 - 0.5`` inside the encoder. Weights start orthogonal (ReLU gain for the
convolutions), biases at zero, as in DrQ-v2.

The loss is TorchRL's ``TD3Loss``, because DrQ-v2 is DDPG with TD3's clipped double Q: a
deterministic actor, two critics whose minimum forms the target, target critics updated by
Polyak averaging and smoothed target actions. ``DDPGLoss`` has a single critic, so it
cannot express the clipped double Q. The settings that make TD3 into DrQ-v2:

* ``delay_actor=False``: DrQ-v2 has no target actor, the target action comes from the
  online actor (the policy delay is 1 too: the actor is updated at every critic update);
* ``policy_noise`` is the current exploration std (DrQ-v2's schedule drives both the
  acting noise and the target smoothing noise), ``noise_clip`` = 0.3;
* ``loss_function="l2"``: DrQ-v2's critic loss is the summed MSE of both critics;
* the TD(0) estimator with ``steps_to_next_obs`` from the ``n``-step batches
  (:class:`~coco_rl.rl.replay.NStepFrameStack`) discounts the bootstrap by ``gamma ** n``;
* the critic loss trains the encoder, the actor sees detached features (DrQ-v2).

Where it differs from DrQ-v2: ``TD3Loss`` takes the actor loss from the first critic
(DrQ-v2: the minimum of both) at the actor's mean action (DrQ-v2: a clipped noisy sample),
and each critic has its own trunk (``TD3Loss`` keeps its critics as a stacked ensemble;
DrQ-v2 shares one trunk between the two Q heads). The two critics are initialised
independently (a list of two modules: ``TD3Loss`` would otherwise redraw the copies
uniformly between the weights' extremes, losing the orthogonal init).

Exploration is TorchRL's ``AdditiveGaussianModule`` with the linear schedule of std
``std_init -> std_end`` over ``std_frames`` frames (stepped with the frame count, action
repeat included), projected onto the action bounds; ``RandomShift`` (pad 4) augments the
observation and next observation of every batch independently. After each critic and
actor step, TorchRL's ``SoftUpdate`` moves the target critics by ``tau``.

Examples:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> from coco_rl.rl import DrQV2Agent, DrQV2Config
    >>> from coco_rl.rl.replay import EpisodeWriter, make_storage, transition_buffer, toy_episode
    >>> agent = DrQV2Agent(Bounded(-1.0, 1.0, (4,)), (3, 8, 8), DrQV2Config.debug(), seed=0)
    >>> storage = make_storage(50)
    >>> _ = EpisodeWriter(storage).add_episodes(toy_episode(10, batch=2))
    >>> batch = transition_buffer(storage, 8, agent.config.frame_stack, agent.config.n_step, agent.config.gamma).sample()
    >>> sorted(agent.update(batch).keys())
    ['loss_actor', 'loss_critic', 'q', 'target_q']
    >>> agent.policy(batch[:2].select("pixels_stack"))["action"].shape
    torch.Size([2, 4])
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, AdditiveGaussianModule, ConvNet
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from .augment import RandomShift
from .env import STACK

__all__ = ["DrQV2Config", "DrQV2Agent", "PixelEncoder", "linear_std"]

FEATURES = "features"


@dataclass
class DrQV2Config:
    """DrQ-v2's hyperparameters (defaults: the paper's, for MetaWorld as the peers run it)."""

    frame_stack: int = 3
    """Frames per observation (the policy sees ``3 * frame_stack`` channels)."""
    conv_channels: int = 32
    """Channels of every encoder convolution."""
    conv_layers: int = 4
    """Encoder convolutions (the first with stride 2, the others ``conv_stride``)."""
    conv_stride: int = 1
    """Stride of the encoder's convolutions after the first (DrQ-v2: 1; 2 halves an update's time on CPUs, docs/rl.md)."""
    feature_dim: int = 50
    """Width of the actor's and critics' trunk (linear + LayerNorm + tanh)."""
    hidden_dim: int = 1024
    """Width of the two hidden layers of the actor and critic MLPs."""
    lr: float = 1e-4
    """Adam learning rate of the encoder + critics and of the actor."""
    batch_size: int = 256
    """Transitions per update."""
    gamma: float = 0.99
    """Discount per agent step."""
    n_step: int = 3
    """Steps of the bootstrapped return."""
    tau: float = 0.01
    """Polyak rate of the target critics (``SoftUpdate``)."""
    std_init: float = 1.0
    """Exploration (and target smoothing) std at frame 0."""
    std_end: float = 0.1
    """... after ``std_frames`` frames."""
    std_frames: int = 100_000
    """Frames (action repeat included) of the linear std schedule."""
    std_clip: float = 0.3
    """Clip of the target smoothing noise (``TD3Loss.noise_clip``)."""
    shift_pad: int = 4
    """Random-shift augmentation: the largest shift in pixels."""
    updates_per_step: int = 2
    """Agent updates per agent step, once the seed frames are collected."""
    seed_frames: int = 4_000
    """Frames of uniformly random actions before learning starts (2,000 agent steps at action repeat 2)."""

    def __post_init__(self):
        for name in ("frame_stack", "conv_channels", "conv_layers", "conv_stride", "feature_dim", "hidden_dim", "batch_size",
                     "n_step", "std_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.std_end > self.std_init:
            raise ValueError(f"std_end={self.std_end} > std_init={self.std_init}: the schedule must not increase")
        if self.updates_per_step < 0 or self.seed_frames < 0 or self.shift_pad < 0:
            raise ValueError("updates_per_step, seed_frames and shift_pad must be >= 0")

    @classmethod
    def paper(cls) -> "DrQV2Config":
        """DrQ-v2's published settings."""
        return cls()

    @classmethod
    def cpu(cls) -> "DrQV2Config":
        """Smaller heads and batches and a strided encoder: ~9 updates per second on one CPU core."""
        return cls(hidden_dim=256, batch_size=64, updates_per_step=1, seed_frames=2_000, std_frames=20_000,
                   conv_stride=2)

    @classmethod
    def debug(cls) -> "DrQV2Config":
        """A network that updates in milliseconds: smoke tests."""
        return cls(conv_channels=8, conv_layers=2, feature_dim=16, hidden_dim=32, batch_size=8, updates_per_step=1,
                   seed_frames=20, std_frames=200)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def linear_std(frames: int, init: float, end: float, duration: int) -> float:
    """The exploration std after ``frames`` frames: ``max(end, init - (init - end) * frames / duration)``.

    Examples:
        >>> [round(linear_std(f, 1.0, 0.1, 100_000), 4) for f in (0, 50_000, 100_000, 200_000)]
        [1.0, 0.55, 0.1, 0.1]
    """
    return max(end, init - (init - end) * min(frames, duration) / duration)


class PixelEncoder(nn.Module):
    """uint8 stacks ``[..., C, H, W]`` -> features ``[..., D]``: ``x / 255 - 0.5`` then a TorchRL ``ConvNet``."""

    def __init__(self, in_channels: int, channels: int = 32, layers: int = 4, stride: int = 1):
        super().__init__()
        self.convnet = ConvNet(in_features=in_channels, num_cells=[channels] * layers, kernel_sizes=3,
                               strides=[2] + [stride] * (layers - 1), paddings=0, activation_class=nn.ReLU)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.to(torch.float32) / 255.0 - 0.5 if pixels.dtype == torch.uint8 else pixels.to(torch.float32) - 0.5
        return self.convnet(x)


def _trunk(repr_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


class _Actor(nn.Module):
    def __init__(self, repr_dim: int, action_dim: int, feature_dim: int, hidden_dim: int):
        super().__init__()
        self.trunk = _trunk(repr_dim, feature_dim)
        self.mlp = MLP(in_features=feature_dim, out_features=action_dim, num_cells=[hidden_dim] * 2,
                       activation_class=nn.ReLU)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(self.trunk(features)))


class _Critic(nn.Module):
    def __init__(self, repr_dim: int, action_dim: int, feature_dim: int, hidden_dim: int):
        super().__init__()
        self.trunk = _trunk(repr_dim, feature_dim)
        self.mlp = MLP(in_features=feature_dim + action_dim, out_features=1, num_cells=[hidden_dim] * 2,
                       activation_class=nn.ReLU)

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([self.trunk(features), action], -1))


def _orthogonal_init(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv2d):
        nn.init.orthogonal_(module.weight, gain=nn.init.calculate_gain("relu"))
        nn.init.zeros_(module.bias)


class DrQV2Agent:
    """DrQ-v2's networks, ``TD3Loss``, optimisers, exploration and augmentation.

    Args:
        action_spec: the env's ``Bounded`` action spec.
        image_shape: one frame ``(C, H, W)``; the encoder takes ``frame_stack * C`` channels.
        config: the hyperparameters (:class:`DrQV2Config`).
        device: where the networks live and update.
        seed: seeds the weight initialisation and the augmentation (``None``: the global RNG).

    Attributes:
        policy: the acting policy (``pixels_stack`` -> ``action``: encoder, actor, Gaussian
            noise); deterministic under ``set_exploration_type(ExplorationType.DETERMINISTIC)``.
        loss: the ``TD3Loss``; ``target_update``: its ``SoftUpdate``.
    """

    def __init__(self, action_spec: Bounded, image_shape=(3, 64, 64), config: DrQV2Config | None = None, *,
                 device: torch.device | str | None = None, seed: int | None = None):
        if not isinstance(action_spec, Bounded):
            raise TypeError(f"DrQ-v2 needs a Bounded (continuous) action spec, got {type(action_spec).__name__}")
        self.config = cfg = config if config is not None else DrQV2Config()
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.action_spec = action_spec.to(self.device)
        action_dim = action_spec.shape[-1]
        c, h, w = image_shape
        fork = torch.random.fork_rng() if seed is not None else contextlib.nullcontext()
        with fork:
            if seed is not None:
                torch.manual_seed(seed)
            self.encoder_net = PixelEncoder(c * cfg.frame_stack, cfg.conv_channels, cfg.conv_layers, cfg.conv_stride)
            with torch.no_grad():
                repr_dim = self.encoder_net(torch.zeros(1, c * cfg.frame_stack, h, w)).shape[-1]
            actor_net = _Actor(repr_dim, action_dim, cfg.feature_dim, cfg.hidden_dim)
            critic_nets = [_Critic(repr_dim, action_dim, cfg.feature_dim, cfg.hidden_dim) for _ in range(2)]
            for net in (self.encoder_net, actor_net, *critic_nets):
                net.apply(_orthogonal_init)
        self.encoder_net.to(self.device)
        self.repr_dim = repr_dim
        self.encoder = TensorDictModule(self.encoder_net, in_keys=[STACK], out_keys=[FEATURES])
        self.actor = TensorDictModule(actor_net.to(self.device), in_keys=[FEATURES], out_keys=["action"])
        critics = [TensorDictModule(n.to(self.device), in_keys=[FEATURES, "action"], out_keys=["state_action_value"])
                   for n in critic_nets]
        self.loss = TD3Loss(self.actor, critics, action_spec=self.action_spec, num_qvalue_nets=2,
                            policy_noise=cfg.std_init, noise_clip=cfg.std_clip, loss_function="l2",
                            delay_actor=False, delay_qvalue=True)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        self.target_update = SoftUpdate(self.loss, tau=cfg.tau)
        self.exploration = AdditiveGaussianModule(self.action_spec, sigma_init=float(cfg.std_init),
                                                  sigma_end=float(cfg.std_end), annealing_num_steps=cfg.std_frames,
                                                  device=self.device)
        self.policy = TensorDictSequential(self.encoder, self.actor, self.exploration)
        self.augment = RandomShift(cfg.shift_pad, in_keys=[STACK, ("next", STACK)], seed=seed, device=self.device)
        critic_params = list(self.encoder_net.parameters()) + list(self.loss.qvalue_network_params.values(True, True))
        self.critic_optim = torch.optim.Adam(critic_params, lr=cfg.lr)
        self.actor_optim = torch.optim.Adam(list(self.loss.actor_network_params.values(True, True)), lr=cfg.lr)
        self.frames = 0
        self.updates = 0

    # ------------------------------------------------------------------ schedule
    def stddev(self, frames: int | None = None) -> float:
        """The exploration std at ``frames`` (default: the agent's frame count), closed form."""
        cfg = self.config
        return linear_std(self.frames if frames is None else frames, cfg.std_init, cfg.std_end, cfg.std_frames)

    def set_frames(self, frames: int) -> None:
        """Advance the schedule to ``frames`` frames: TorchRL's annealing of the acting noise
        and the same std for the target smoothing noise (no host sync: a Python float)."""
        delta = int(frames) - self.frames
        if delta < 0:
            raise ValueError(f"frames go forward only: {frames} < {self.frames}")
        if delta:
            self.exploration.step(delta)
        self.frames = int(frames)
        self.loss.policy_noise = self.stddev()

    # ------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> TensorDict:
        """One critic and one actor step on ``batch`` (frame-stacked ``n``-step transitions:
        ``pixels_stack``, ``action``, ``("next", "pixels_stack" | "reward" | "done" |
        "terminated")``, ``steps_to_next_obs``), then the target update. Returns detached
        diagnostics (``loss_critic``, ``loss_actor``, ``q``, ``target_q``)."""
        keys = [STACK, "action", ("next", STACK), ("next", "reward"), ("next", "done"), ("next", "terminated"),
                "steps_to_next_obs"]
        missing = [k for k in keys[:-1] if batch.get(k, None) is None]
        if missing:
            raise KeyError(f"DrQV2Agent.update: the batch lacks {missing}; sample it with transition_buffer(...)")
        td = self.augment(batch.select(*keys, strict=False).to(self.device))
        td.set(FEATURES, self.encoder_net(td.get(STACK)))
        with torch.no_grad():
            td.set(("next", FEATURES), self.encoder_net(td.get(("next", STACK))))
        loss_q, meta = self.loss.value_loss(td)
        self.critic_optim.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_optim.step()
        actor_td = TensorDict({FEATURES: td.get(FEATURES).detach()}, batch_size=td.batch_size)
        loss_pi, _ = self.loss.actor_loss(actor_td)
        self.actor_optim.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.actor_optim.step()
        self.target_update.step()
        self.updates += 1
        return TensorDict(loss_critic=loss_q.detach(), loss_actor=loss_pi.detach(), q=meta["pred_value"].mean(),
                          target_q=meta["target_value"].mean(), batch_size=[])

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of the agent under unique names (no shared storage: safetensors-ready)."""
        out = {}
        for prefix, module in (("encoder", self.encoder_net), ("loss", self.loss), ("exploration", self.exploration)):
            for k, v in module.state_dict().items():
                out[f"{prefix}.{k}"] = v.detach().clone().contiguous()
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        for prefix, module in (("encoder", self.encoder_net), ("loss", self.loss), ("exploration", self.exploration)):
            part = {k[len(prefix) + 1:]: v for k, v in state.items() if k.startswith(prefix + ".")}
            module.load_state_dict(part)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"critic": self.critic_optim, "actor": self.actor_optim}

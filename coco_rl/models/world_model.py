"""The world model: tokenizer + action-conditioned transformer + reward head, as a
TensorDict module.

Verbs follow the paper: ``encode`` frames to tokens ``Z = E(S)``, ``predict`` future tokens
with teacher forcing ``p(Z_{t+1:t+K} | Z_<=t, A)``, ``imagine`` an open-loop rollout of
``H`` frames (any ``H``: the window slides as the env's does), ``decode`` tokens back to frames ``S = D(Z)``.

As a module, ``model(td)`` runs teacher-forced prediction on a ``[B, T]`` clip of the data
contract (``pixels``, ``action``, ``("next", "pixels")``, or precomputed ``tokens`` /
``("next", "tokens")``) and writes, aligned with ``t`` (the transition ``t -> t+1``):
``("wm", "logits")`` ``[B, T, N, V]``, ``("wm", "hidden")`` ``[B, T, N, D]``,
``("wm", "reward")`` and ``("wm", "termination_logit")`` ``[B, T, 1]``,
``("wm", "target")`` ``[B, T, N]`` and ``("wm", "mask")`` ``[B, T]`` (False for the first
``context_frames - 1`` steps, which only serve as context).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="minigrid"))
    >>> clip = TensorDict(
    ...     pixels=torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8),
    ...     action=torch.nn.functional.one_hot(torch.randint(0, 4, (2, 3)), 4),
    ...     next=TensorDict(pixels=torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8), batch_size=[2, 3]),
    ...     batch_size=[2, 3],
    ... )
    >>> model(clip)["wm", "logits"].shape
    torch.Size([2, 3, 64, 1000])
    >>> ctx = model.encode(clip["pixels"][:, :1])                       # (B, C, N)
    >>> out = model.imagine(ctx, clip["action"])                         # greedy, KV-cached
    >>> out["tokens"].shape, out["pixels"].shape, out["pixels"].dtype
    (torch.Size([2, 3, 64]), torch.Size([2, 3, 3, 64, 64]), torch.uint8)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..actions import ActionAlgebra, get_algebra
from ..frames import to_uint8
from .tokenizer import TokenizerConfig, VideoTokenizer
from .transformer import TransformerConfig, make_transformer

__all__ = ["WorldModelConfig", "CoCoWorldModel", "PRESETS", "RETIRED_FIELDS"]

PRESETS = ("tiny", "small", "medium", "ivideogpt")

RETIRED_FIELDS = {"factored_head": False}
"""Transformer options retired after their studies, with the value that made them a no-op:
a checkpoint holding that value loads (the field is dropped), any other is an error."""
RETIRED_HOW = {"factored_head": "the FSQ digit head did not help (docs/studies/metaworld_context_frames.md): retrain "
                                "the model with the joint head, or load it with coco_rl at commit 1309ec9 or earlier"}


@dataclass
class WorldModelConfig:
    """Everything needed to rebuild a world model (stored in checkpoints as JSON)."""

    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig.tiny)
    """Tokenizer architecture."""
    transformer: TransformerConfig = field(default_factory=TransformerConfig.tiny)
    """Transformer architecture (vocabulary, frame size and action size are synced)."""
    algebra: str = "minigrid"
    """Action algebra preset (:func:`coco_rl.actions.get_algebra`)."""
    context_frames: int = 1
    """Real frames the model conditions on."""

    def __post_init__(self):
        if isinstance(self.tokenizer, dict):
            self.tokenizer = TokenizerConfig(**self.tokenizer)
        if isinstance(self.transformer, dict):
            self.transformer = TransformerConfig(**self.transformer)
        alg = get_algebra(self.algebra)
        t = self.transformer
        t.vocab_size = self.tokenizer.vocab_size
        t.code_levels = tuple(self.tokenizer.levels)
        t.tokens_per_frame = self.tokenizer.tokens_per_frame
        t.action_dim = alg.n
        t.discrete = alg.kind == "discrete"
        if not 1 <= self.context_frames < t.max_frames:
            raise ValueError(f"context_frames={self.context_frames} must be in [1, max_frames={t.max_frames})")

    @classmethod
    def preset(cls, size: str = "tiny", *, algebra: str = "minigrid", context_frames: int = 1,
               horizon: int = 10) -> "WorldModelConfig":
        """``tiny`` (CPU, tests), ``small``, ``medium``, ``ivideogpt`` (12 layers, 768 wide, 12 heads).

        ``horizon`` future frames fit after the context: ``max_frames = context + horizon``.
        Any other field is set on the result (``coco_rl.cli.set_options(cfg, {"transformer.decoding": "token"})``).
        """
        if size not in PRESETS:
            raise ValueError(f"unknown size {size!r}; presets are {PRESETS}")
        tok = TokenizerConfig.tiny() if size in ("tiny", "small") else TokenizerConfig()
        tf = getattr(TransformerConfig, size)(max_frames=context_frames + horizon)
        return cls(tokenizer=tok, transformer=tf, algebra=algebra, context_frames=context_frames)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "WorldModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown world-model config fields {sorted(unknown)}; expected {sorted(known)}")
        tok = dict(data.get("tokenizer", {}))
        if "levels" in tok:
            tok["levels"] = tuple(tok["levels"])
        tf = dict(data.get("transformer", {}))
        # configs written before frame decoding existed describe token-decoded models
        tf.setdefault("decoding", "token")
        tf.setdefault("refine_layers", 0)  # and configs written before the refiner describe models without one
        for name, default in RETIRED_FIELDS.items():  # a retired option at its default changed nothing
            if name in tf and tf.pop(name) != default:
                raise ValueError(f"world-model config: transformer.{name}={data['transformer'][name]!r} is a retired "
                                 f"option (a model of it cannot be built); {RETIRED_HOW[name]}")
        try:
            return cls(
                tokenizer=TokenizerConfig(**tok),
                transformer=TransformerConfig(**tf),
                **{k: v for k, v in data.items() if k not in ("tokenizer", "transformer")},
            )
        except TypeError as err:
            raise ValueError(f"bad world-model config: {err}") from None


class CoCoWorldModel(TensorDictModuleBase):
    """Tokenizer + transformer; see the module docstring for the TensorDict interface."""

    def __init__(self, config: WorldModelConfig, *, device: torch.device | str | None = None):
        super().__init__()
        self.config = config
        self.algebra: ActionAlgebra = get_algebra(config.algebra)
        self.tokenizer = VideoTokenizer(config.tokenizer)
        self.transformer = make_transformer(config.transformer)
        self.in_keys = ["pixels", "action", ("next", "pixels")]
        self.out_keys = [("wm", k) for k in ("logits", "hidden", "reward", "termination_logit", "target", "mask")]
        if device is not None:
            self.to(device)

    @property
    def device(self) -> torch.device:
        return self.transformer.tok_emb.weight.device

    @property
    def tokens_per_frame(self) -> int:
        return self.config.tokenizer.tokens_per_frame

    # ------------------------------------------------------------------ verbs
    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """Frames ``[..., 3, H, W]`` -> tokens ``[..., N]`` (no gradient)."""
        return self.tokenizer.encode(pixels.to(self.device))

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Tokens ``[..., N]`` -> frames ``[..., 3, H, W]`` float in [0, 1]."""
        return self.tokenizer.decode(tokens.to(self.device))

    def check_actions(self, actions: torch.Tensor) -> None:
        try:
            self.algebra.validate(actions, "onehot")
        except ValueError as err:
            raise ValueError(f"world model ({self.config.algebra} actions): {err}") from None

    def predict(self, context: torch.Tensor, actions: torch.Tensor, future: torch.Tensor) -> TensorDict:
        """Teacher-forced: context ``[B, C, N]``, actions ``[B, K, A]``, future ``[B, K, N]``
        -> TensorDict ``[B, K]`` with ``logits``, ``hidden``, ``reward``, ``termination_logit``."""
        return self.transformer(context, actions, future)

    @torch.no_grad()
    def imagine(
        self,
        context: torch.Tensor,
        actions: torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
        cache: str = "full",
        decode: bool = True,
    ) -> TensorDict:
        """Open-loop imagination of ``H = actions.shape[1]`` frames for a batch of action
        sequences. ``context`` is tokens ``[B, C, N]`` or frames ``[B, C, 3, H, W]``.

        Any ``H``: the window holds up to ``max_frames`` frames (context, then imagined) and,
        when full, drops its oldest frame before each new one, exactly as
        :class:`~coco_rl.envs.CoCoWorldModelEnv` does (both run
        :mod:`coco_rl.models.window`). ``cache`` as in
        :meth:`~coco_rl.models.WorldTransformer.generate`.

        Returns a TensorDict ``[B, H]``: ``tokens``, ``reward``, ``termination_logit`` and,
        with ``decode``, ``pixels`` (uint8).

        Examples:
            >>> import torch
            >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
            >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2)).eval()   # max_frames 3
            >>> ctx = torch.randint(0, 1000, (2, 1, 64))
            >>> actions = torch.nn.functional.one_hot(torch.randint(0, 4, (2, 5)), 4)
            >>> model.imagine(ctx, actions, decode=False)["tokens"].shape                    # past max_frames
            torch.Size([2, 5, 64])
        """
        if context.dtype == torch.uint8 or context.is_floating_point():
            context = self.encode(context)
        self.check_actions(actions)
        out = self.transformer.generate(
            context.to(self.device), actions.to(self.device), temperature=temperature, top_k=top_k,
            generator=generator, cache=cache,
        )
        if decode:
            out["pixels"] = to_uint8(self.decode(out["tokens"]))
        return out

    # ------------------------------------------------------- TensorDict API
    def clip_tokens(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, T]`` clip -> tokens of all ``T + 1`` frames ``[B, T+1, N]`` and actions ``[B, T, A]``."""
        if td.batch_dims != 2:
            raise ValueError(f"expected a [B, T] clip, got batch_size {tuple(td.batch_size)}")
        if "action" not in td.keys():
            raise KeyError(f"clip has no 'action' entry; keys: {sorted(map(str, td.keys(True, True)))}")
        if "tokens" in td.keys() and ("next", "tokens") in td.keys(True):
            tok, nxt = td["tokens"], td["next", "tokens"]
        else:
            for key in ("pixels", ("next", "pixels")):
                if td.get(key, None) is None:
                    raise KeyError(f"clip has neither tokens nor {key!r}; keys: {sorted(map(str, td.keys(True, True)))}")
            tok, nxt = self.encode(td["pixels"]), self.encode(td["next", "pixels"][:, -1:])
            return torch.cat([tok, nxt], 1), td["action"]
        return torch.cat([tok, nxt[:, -1:]], 1), td["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        frames, actions = self.clip_tokens(tensordict)
        actions = actions.to(self.device)
        self.check_actions(actions)
        b, t = tensordict.batch_size
        c = self.config.context_frames
        if t < c:
            raise ValueError(f"clip of {t} steps is shorter than context_frames={c}")
        out = self.predict(frames[:, :c], actions[:, c - 1 :], frames[:, c:])  # (B, T-C+1)
        pad = c - 1

        def aligned(x):
            if pad == 0:
                return x
            return torch.cat([x.new_zeros(b, pad, *x.shape[2:]), x], 1)

        mask = torch.ones(b, t, dtype=torch.bool, device=frames.device)
        mask[:, :pad] = False
        tensordict.set(("wm", "logits"), aligned(out["logits"]))
        tensordict.set(("wm", "hidden"), aligned(out["hidden"]))
        tensordict.set(("wm", "reward"), aligned(out["reward"]))
        tensordict.set(("wm", "termination_logit"), aligned(out["termination_logit"]))
        tensordict.set(("wm", "target"), aligned(frames[:, c:]))
        tensordict.set(("wm", "mask"), mask)
        return tensordict

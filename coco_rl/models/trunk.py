"""What both sequence layouts of the world transformer share: token, frame-position,
in-frame-slot and action embeddings, the causal blocks run over a KV cache, the token,
reward and termination heads, the greedy and sampled readouts, and open-loop generation.

A layout (:class:`~coco_rl.models.transformer.WorldTransformer`, frame decoding;
:class:`~coco_rl.models.token_transformer.TokenTransformer`, token decoding) says how
frames become a sequence: its causal group (``_group``: the positions that see each other),
its teacher-forced pass (``_teacher_forced``), and its cached and uncached steps
(``_prefill``, ``_extend``, ``_uncached``). :func:`~coco_rl.models.transformer.make_transformer`
builds the one a config's ``decoding`` names.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Literal

import torch
import torch.nn as nn
import torch.nn.functional as F
from tensordict import TensorDict

from .blocks import Block, KVCache, SlotRewardHead
from .refine import FrameRefiner
from .tokenizer import FSQ

if TYPE_CHECKING:  # the config lives with the layouts it selects
    from .transformer import TransformerConfig

__all__ = ["TransformerTrunk", "READOUTS"]

# the greedy readouts of a token: the most likely code, or the code each FSQ digit's expectation rounds to
READOUTS = ("argmax", "mean")

# how a step picks a token: (temperature, top_k, generator), as in `TransformerTrunk._choose`
Pick = tuple[float, "int | None", "torch.Generator | None"]


class TransformerTrunk(nn.Module, ABC):
    """The causal decoder: token/action embeddings, blocks, token, reward and termination heads.
    A subclass sets ``decoding`` and implements its layout (see the module docstring)."""

    decoding: str

    def __init__(self, config: TransformerConfig):
        super().__init__()
        if config.decoding != self.decoding:
            raise ValueError(f"{type(self).__name__} is the {self.decoding!r} decoding, got config.decoding="
                             f"{config.decoding!r}: build it with make_transformer(config)")
        self.config = config
        d = config.n_embd
        self.tok_emb = nn.Embedding(config.vocab_size, d)
        self.frame_emb = nn.Embedding(config.max_frames, d)
        self.slot_emb = nn.Embedding(config.frame_len, d)
        self.sof_context = nn.Parameter(torch.zeros(d))
        self.sof_future = nn.Parameter(torch.zeros(d))
        if config.discrete:
            self.action_emb = nn.Embedding(config.action_dim, d)
        else:
            self.action_emb = nn.Linear(config.action_dim, d, bias=False)
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(d, bias=config.bias)
        self.lm_head = nn.Linear(d, config.vocab_size, bias=False)
        # the mean readout's code of every index; empty (None) until that readout is asked for
        self.register_buffer("code_table", None, persistent=False)
        if config.readout == "mean":
            self._build_code_table()
        # created only when asked for: checkpoints without it keep loading strictly
        self.copy_gain = nn.Parameter(torch.tensor(float(config.copy_logit))) if config.copy_logit > 0 else None
        self.reward_head = nn.Linear(d, 1) if config.reward_head == "linear" else SlotRewardHead(d, config.tokens_per_frame)
        self.termination_head = nn.Linear(d, 1)
        self._init_stack(self, config.n_layer)
        if not config.discrete:
            nn.init.zeros_(self.action_emb.weight)  # the action pathway starts neutral
        # episodes rarely end: an untrained model should not terminate imagined rollouts
        nn.init.constant_(self.termination_head.bias, -4.0)
        # built last, so that a model without it draws the same initial weights as before it existed
        self.refiner = FrameRefiner(config) if config.refine_layers > 0 else None
        if self.refiner is not None:
            self._init_stack(self.refiner, config.n_layer + config.refine_layers)

    @classmethod
    def _init_stack(cls, module: nn.Module, depth: int) -> None:
        """GPT-2's initialisation of ``module``: N(0, 0.02) linear maps and embeddings, the
        residual projections scaled down by ``sqrt(2 * depth)`` for ``depth`` blocks in a row."""
        module.apply(cls._init_weights)
        for name, p in module.named_parameters():
            if name.endswith("proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * depth))

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ------------------------------------------------------------- embeddings
    def embed_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """``[B, K, A]`` one-hot or continuous -> ``[B, K, D]``."""
        if actions.shape[-1] != self.config.action_dim:
            raise ValueError(f"actions must have last dim {self.config.action_dim}, got shape {tuple(actions.shape)}")
        if self.config.discrete:
            a = actions.to(torch.uint8) if actions.dtype == torch.bool else actions
            return self.action_emb(a.argmax(-1))
        return self.action_emb(actions.to(self.tok_emb.weight.dtype))

    def reward(self, slots: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
        """The reward head on a frame's slot states ``[..., N, D]`` (``"slots"``) or their summary
        ``[..., D]`` (``"linear"``) -> ``[..., 1]``; under stop-gradient with ``detach_heads``."""
        x = slots if self.config.reward_head == "slots" else pooled
        return self.reward_head(x.detach() if self.config.detach_heads else x)

    def logits(self, hidden: torch.Tensor, current: torch.Tensor | None = None) -> torch.Tensor:
        """``hidden [..., N, D]`` -> ``[..., N, V]``; with ``copy_logit``, slot ``j``'s logit of
        ``current[..., j]`` (the token it holds now) gains the learned ``copy_gain``."""
        out = self.lm_head(hidden)
        if self.copy_gain is None or current is None:
            return out
        bonus = self.copy_gain.to(out.dtype).expand(current.shape).unsqueeze(-1)
        return out.scatter_add(-1, current.unsqueeze(-1), bonus)

    def refined(self, hidden: torch.Tensor, logits: torch.Tensor, pick: Pick) -> torch.Tensor:
        """A generated frame's tokens ``[..., N]`` from the trunk's ``logits [..., N, V]``: its
        picks, then the refiner's passes over the slots picked with probability below
        ``refine_threshold`` (:mod:`coco_rl.models.refine`; the trunk's picks without a refiner)."""
        tokens = self._choose(logits, *pick)
        if self.refiner is None:
            return tokens
        threshold, passes = self.config.refine_threshold, self.config.refine_passes
        committed = self._confidence(logits, tokens) >= threshold  # (..., N)
        for p in range(passes):
            if bool(committed.all()):
                break
            new_logits = self.refiner(hidden, tokens.masked_fill(~committed, self.refiner.mask_token))
            new = self._choose(new_logits, *pick)
            tokens = torch.where(committed, tokens, new)
            committed = committed | (self._confidence(new_logits, new) >= threshold) | (p == passes - 1)
        return tokens

    @staticmethod
    def _confidence(logits: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """The softmax probability of each picked token: ``[..., V]``, ``[...]`` -> ``[...]``."""
        return logits.float().softmax(-1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)

    # ------------------------------------------------------------ generation
    def _build_code_table(self) -> None:
        cfg = self.config
        if math.prod(cfg.code_levels) != cfg.vocab_size:
            raise ValueError(f"readout='mean' needs code_levels whose product is vocab_size={cfg.vocab_size}, "
                             f"got {cfg.code_levels}")
        self._code_fsq = FSQ(cfg.code_levels)
        self.code_table = self._code_fsq.indices_to_codes(torch.arange(cfg.vocab_size, device=self.lm_head.weight.device))

    def set_readout(self, readout: str) -> None:
        """Switch a trained model's greedy readout (``"argmax"`` or ``"mean"``; see
        ``TransformerConfig.readout``). The config follows, so a checkpoint saved afterwards
        keeps the new readout.

        Examples:
            >>> from coco_rl.models.transformer import TransformerConfig, WorldTransformer
            >>> net = WorldTransformer(TransformerConfig.tiny(vocab_size=8, tokens_per_frame=4, action_dim=2,
            ...                                               code_levels=(2, 4)))
            >>> net.set_readout("mean")
            >>> logits = torch.tensor([9.0, 0, 9, 0, 0, 0, 9, 0])  # codes 0, 2, 6: digits (-1, -2), (-1, -1), (-1, 1)
            >>> int(net.mean_code(logits)), int(logits.argmax())  # the mean (-1, -2/3) rounds to code 2
            (2, 0)
        """
        if readout not in READOUTS:
            raise ValueError(f"readout must be 'argmax' or 'mean', got {readout!r}")
        if readout == "mean" and self.code_table is None:
            self._build_code_table()
        self.config.readout = readout

    def mean_code(self, logits: torch.Tensor) -> torch.Tensor:
        """``[..., V]`` -> the code each digit's expectation rounds to, ``[...]`` (``readout="mean"``)."""
        dtype = torch.promote_types(logits.dtype, torch.float32)  # rounding needs more than half precision
        q = logits.to(dtype).softmax(-1) @ self.code_table.to(dtype)  # (..., d), on the FSQ scale
        levels = self._code_fsq.levels
        return self._code_fsq.codes_to_indices(torch.minimum(torch.maximum(q.round(), -(levels // 2)), (levels - 1) // 2))

    def _choose(self, logits: torch.Tensor, temperature: float, top_k: int | None, generator) -> torch.Tensor:
        """``_pick`` with the config's greedy ``readout`` (a layout's steps call it with their ``Pick``)."""
        if temperature <= 0 and self.config.readout == "mean":
            return self.mean_code(logits)
        return self._pick(logits, temperature, top_k, generator)

    @staticmethod
    def _pick(logits: torch.Tensor, temperature: float, top_k: int | None, generator) -> torch.Tensor:
        """Greedy (``temperature <= 0``) or a sample of ``softmax(logits / temperature)``,
        restricted to the ``top_k`` largest logits when given: ``[..., V] -> [...]``."""
        if temperature <= 0:
            return logits.argmax(-1)
        if top_k is not None and top_k < logits.shape[-1]:
            # sample among the k survivors only: the same distribution as masking the rest to
            # -inf, without a softmax and a multinomial over the whole vocabulary per position
            values, index = torch.topk(logits, top_k, dim=-1, sorted=False)  # order is irrelevant here
            probs = (values / temperature).softmax(-1)
            choice = torch.multinomial(probs.flatten(0, -2), 1, generator=generator).view(probs.shape[:-1] + (1,))
            return index.gather(-1, choice).squeeze(-1)
        probs = (logits / temperature).softmax(-1)
        return torch.multinomial(probs.flatten(0, -2), 1, generator=generator).view(probs.shape[:-1])

    def new_cache(self, batch: int, device=None, dtype=None) -> KVCache:
        w = self.tok_emb.weight
        return KVCache(self.config, batch, device or w.device, dtype or w.dtype)

    # ------------------------------------------------------------------ core
    def _attention_mask(self, t: int, cache: KVCache | None, key_valid: torch.Tensor | None) -> torch.Tensor | str | None:
        """The mask of ``t`` new positions (see :meth:`blocks.Attention.forward`): ``"causal"`` or
        ``None`` while no row is padded and the layout allows it, else a boolean mask,
        ``[B, 1, t, keys]`` for padded rows. A position sees every earlier causal group
        (a token under token decoding, a frame block under frame decoding) and its own."""
        start = 0 if cache is None else cache.length
        end = start + t
        g = self._group
        valid = key_valid
        if cache is not None and (key_valid is not None or cache.valid is not None):
            if cache.valid is None:
                cache.valid = torch.ones(cache.batch, cache.capacity, dtype=torch.bool, device=self.tok_emb.weight.device)
            cache.valid[:, start:end] = True if key_valid is None else key_valid
            valid = cache.valid[:, :end]
        spans_groups = (end - 1) // g > start // g  # some new query must not see a later new key
        if valid is None:
            if not spans_groups:
                return None
            if cache is None and g == 1:
                return "causal"
        device = self.tok_emb.weight.device
        keys = torch.arange(end, device=device)
        queries = torch.arange(start, end, device=device)[:, None]
        allowed = keys // g <= queries // g  # (t, keys)
        if valid is None:
            return allowed
        # a padding query sees itself, so that no softmax row is empty (NaN); real queries never see padding
        return (allowed & (valid[:, None, :] | (keys == queries)))[:, None]

    def _run(self, x: torch.Tensor, cache: KVCache | None = None, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        mask = self._attention_mask(x.shape[1], cache, key_valid)
        x = self.drop(x)
        for i, block in enumerate(self.blocks):
            x = block(x, cache, i, mask)
        if cache is not None:
            cache.length += x.shape[1]
        return self.ln_f(x)

    def _check(self, context, actions, future):
        if context.ndim != 3 or context.shape[-1] != self.config.tokens_per_frame or context.dtype != torch.long:
            raise ValueError(
                f"context tokens must be int64 [B, C, {self.config.tokens_per_frame}], got {context.dtype} {tuple(context.shape)}"
            )
        if future is not None and (future.shape[0] != context.shape[0] or future.shape[2:] != context.shape[2:]):
            raise ValueError(f"future tokens {tuple(future.shape)} do not match context {tuple(context.shape)}")
        if actions is not None and (actions.ndim != 3 or actions.shape[0] != context.shape[0]):
            raise ValueError(f"actions must be [B, K, A] with B={context.shape[0]}, got {tuple(actions.shape)}")
        if future is not None and actions is not None and actions.shape[1] != future.shape[1]:
            raise ValueError(f"{actions.shape[1]} actions for {future.shape[1]} future frames")

    # ---------------------------------------------------------------- layout
    @property
    @abstractmethod
    def _group(self) -> int:
        """Positions per causal group: a position sees its own group and every earlier one."""

    @abstractmethod
    def _teacher_forced(
        self, context: torch.Tensor, actions: torch.Tensor, future: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The states that predict each future token ``[B, K, N, D]`` (in grid order), the
        state the heads read per frame ``[B, K, D]``, and the tokens each slot holds
        ``[B, K, N]`` (``None``: no copy bonus)."""

    @abstractmethod
    def _prefill(self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor,
                 cache: KVCache) -> None:
        """:meth:`prefill_window` into a cache known to be empty."""

    @abstractmethod
    def _extend(self, cache: KVCache, action: torch.Tensor, frame_index: int | torch.Tensor, pick: Pick):
        """:meth:`extend_frame` at a checked ``frame_index``."""

    @abstractmethod
    def _uncached(self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor,
                  action: torch.Tensor, pick: Pick):
        """:meth:`frame_uncached`."""

    # ------------------------------------------------------------------- API
    def forward(self, context: torch.Tensor, actions: torch.Tensor, future: torch.Tensor) -> TensorDict:
        """Teacher-forced prediction of ``future`` ``[B, K, N]`` from ``context`` ``[B, C, N]``
        under ``actions`` ``[B, K, A]``.

        Returns a TensorDict ``[B, K]``: ``logits`` ``[N, V]``, ``hidden`` ``[N, D]`` (the
        states that predict each future token, in grid order), ``reward`` and
        ``termination_logit`` ``[1]``; with a refiner, in training mode, also ``refined_logits``
        ``[N, V]``, its prediction of each future frame with the slots ``refine_mask`` ``[N]``
        masked (:mod:`coco_rl.models.refine`).
        """
        self._check(context, actions, future)
        hidden, last, current = self._teacher_forced(context, actions, future)
        logits = self.logits(hidden, current)
        out = TensorDict(
            logits=logits,
            hidden=hidden,
            reward=self.reward(hidden, last),
            termination_logit=self.termination_head(last.detach() if self.config.detach_heads else last),
            batch_size=future.shape[:2],
        )
        if self.refiner is not None and self.training:  # the refiner's masked-token objective
            mask = self.refiner.mask_share(future)  # (B, K, N)
            out["refined_logits"] = self.refiner(hidden, future.masked_fill(mask, self.refiner.mask_token))
            out["refine_mask"] = mask
        return out

    def prefill_window(
        self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor, cache: KVCache
    ) -> None:
        """Run a left-padded window (:class:`~coco_rl.models.window.FrameWindow` prefix:
        ``tokens [B, F, N]``, ``actions [B, F, A]``, row ``b`` valid in its last ``frames[b]``
        frames, the first ``context[b]`` of them context) into an empty cache."""
        if cache.length or cache.pending is not None:
            raise RuntimeError("prefill expects an empty cache")
        self._prefill(tokens, actions, frames, context, cache)

    def extend_frame(
        self,
        cache: KVCache,
        action: torch.Tensor,
        frame_index: int | torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Generate frame ``frame_index`` (an int, or one position per row ``[B]``) under
        ``action`` ``[B, A]`` on top of the cache.

        Returns ``(tokens [B, N], reward [B, 1], termination_logit [B, 1])``; the cache then
        holds the new frame too.
        """
        if int(torch.as_tensor(frame_index).max()) >= self.config.max_frames:
            raise ValueError(f"frame {frame_index} beyond max_frames={self.config.max_frames}")
        return self._extend(cache, action, frame_index, (temperature, top_k, generator))

    def frame_uncached(
        self,
        tokens: torch.Tensor,
        actions: torch.Tensor,
        frames: torch.Tensor,
        context: torch.Tensor,
        action: torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The next frame after a left-padded window, recomputing the whole sequence (for every
        token under token decoding): the reference for the KV cache. Same returns as :meth:`extend_frame`."""
        return self._uncached(tokens, actions, frames, context, action, (temperature, top_k, generator))

    @torch.no_grad()
    def generate(
        self,
        context: torch.Tensor,
        actions: torch.Tensor,
        *,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
        cache: Literal["full", "frame", "none"] = "full",
    ) -> TensorDict:
        """Open-loop generation of ``K = actions.shape[1]`` frames, any ``K``: past
        ``max_frames`` the window drops its oldest frame before each new one, exactly as
        :class:`~coco_rl.envs.CoCoWorldModelEnv` does (one implementation:
        :class:`~coco_rl.models.window.WindowImaginer`).

        ``cache``: ``"full"`` keeps one KV cache across frames; ``"frame"`` re-encodes the
        whole prefix before each frame and caches only within it (what iVideoGPT does);
        ``"none"`` recomputes the full sequence for every frame, and under token decoding
        for every token (the reference).
        Greedy by default; ``temperature > 0`` samples, optionally from the ``top_k``.
        """
        from .window import FrameWindow, WindowImaginer

        self._check(context, actions, None)
        if cache not in ("full", "frame", "none"):
            raise ValueError(f"cache must be 'full', 'frame' or 'none', got {cache!r}")
        b, k = context.shape[0], actions.shape[1]
        window = FrameWindow.start(context, self.config.max_frames, actions.shape[-1], actions.dtype)
        imaginer = WindowImaginer(self)
        frames, rewards, terms = [], [], []
        for f in range(k):
            tok, r, term, window = imaginer.step(
                window, actions[:, f], cache=cache, temperature=temperature, top_k=top_k, generator=generator
            )
            frames.append(tok)
            rewards.append(r)
            terms.append(term)
        return TensorDict(
            tokens=torch.stack(frames, 1),
            reward=torch.stack(rewards, 1),
            termination_logit=torch.stack(terms, 1),
            batch_size=[b, k],
        )

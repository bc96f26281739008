"""``CoCoWorldModelEnv``: a trained world model as a TorchRL ``ModelBasedEnvBase``.

Each step imagines the next frame under the given action and returns its pixels, the
predicted reward and termination. The env has ``batch_size=()``: any leading batch
shape works, so TorchRL planners (``CEMPlanner``, ``MPPIPlanner``), collectors,
transforms and replay buffers use it like any other env.

The state travels in the TensorDict (observation *and* state specs), never in place:

=================  ==================  =====================================================
key                shape               meaning
=================  ==================  =====================================================
``pixels``         ``[3, H, W]`` uint8  the latest frame (real at reset, imagined after)
``tokens``         ``[W, N]`` int64     token window: the last ``frames`` rows are valid
``window_action``  ``[W, A]``           the action that led to each frame of the window
``frames``         ``[1]`` int64        how many window rows are valid
``context``        ``[1]`` int64        how many of them are real context frames
=================  ==================  =====================================================

A key/value cache over the window is kept inside the env. A step whose window matches
the cached prefix extends the cache; any other step (a new rollout, a planner's fresh
candidates, a window that slid past ``max_frames``) recomputes from the window the
TensorDict carries, so rollouts are identical with and without the cache. Past
``max_frames`` frames the window slides and every step recomputes (plan within
``max_frames - context`` steps to keep the cache's speed).

Examples:
    >>> import torch
    >>> from coco_rl.envs import CoCoWorldModelEnv
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = CoCoWorldModelEnv(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=4)))
    >>> frames = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)   # (C, 3, H, W) real context
    >>> reset_td = env.context(frames)
    >>> check_env_specs(env, tensordict=reset_td)
    >>> rollout = env.rollout(3, tensordict=env.reset(reset_td), auto_reset=False)
    >>> env.cache_hits, env.cache_misses = 0, 0
    >>> rollout = env.rollout(3, tensordict=env.reset(reset_td), auto_reset=False)
    >>> env.cache_hits, env.cache_misses  # one prefill, then the cache follows the rollout
    (2, 1)
    >>> rollout["next", "pixels"].shape, rollout["next", "reward"].shape
    (torch.Size([3, 3, 64, 64]), torch.Size([3, 1]))
"""

from __future__ import annotations

import os
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from ..models.checkpoint import load_checkpoint
from ..models.tokenizer import VideoTokenizer
from ..models.transformer import KVCache
from ..models.world_model import CoCoWorldModel

__all__ = ["CoCoWorldModelEnv"]

_STATE_KEYS = ("pixels", "tokens", "window_action", "frames", "context")


class CoCoWorldModelEnv(ModelBasedEnvBase):
    """Imagined rollouts of a :class:`~coco_rl.models.CoCoWorldModel`.

    Args:
        ckpt: a checkpoint folder or a world-model object.
        device: where the model runs (default: the checkpoint on CPU / the model's device).
        temperature: 0 for greedy decoding, > 0 to sample (seeded by ``set_seed``).
        top_k: sample from the ``top_k`` most likely tokens.
        use_cache: keep the cross-frame KV cache (``False`` recomputes every step).
        terminate: end episodes where the termination head says so (``sigmoid > 0.5``).
        context_source: optional callable ``batch_size -> frames [*batch, C, 3, H, W]``
            of real frames used when ``reset`` is called without context (collectors).
    """

    def __init__(
        self,
        ckpt: str | os.PathLike | CoCoWorldModel,
        *,
        device: torch.device | str | None = None,
        temperature: float = 0.0,
        top_k: int | None = None,
        use_cache: bool = True,
        terminate: bool = True,
        context_source: Callable[[torch.Size], torch.Tensor] | None = None,
    ):
        if isinstance(ckpt, CoCoWorldModel):
            model = ckpt if device is None else ckpt.to(device)
        else:
            model = load_checkpoint(ckpt, device=device)
        device = model.device if device is None else torch.device(device)
        super().__init__(world_model=model, device=device, batch_size=torch.Size([]))
        self.model = model.eval()
        self.sample_temperature = temperature
        self.sample_top_k = top_k
        self.use_cache = use_cache
        self.terminate = terminate
        self.context_source = context_source
        self._generator = torch.Generator(device=device)
        self._kv: tuple[KVCache, dict[str, torch.Tensor]] | None = None
        self.cache_hits = 0
        self.cache_misses = 0
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        cfg = self.model.config
        alg = self.model.algebra
        n, w = cfg.tokenizer.tokens_per_frame, cfg.transformer.max_frames
        s = cfg.tokenizer.image_size
        dev = self.device
        if alg.kind == "discrete":
            action = OneHot(alg.n, dtype=torch.long, device=dev)
        elif alg.low is None:
            action = Unbounded((alg.n,), device=dev)
        else:  # exactly the bounds the model's action check enforces
            action = Bounded(alg.low, alg.high, (alg.n,), device=dev)
        self.action_spec = action
        window_action = action.clone().expand(w, *action.shape)
        state = Composite(
            pixels=Bounded(0, 255, (3, s, s), dtype=torch.uint8, device=dev),
            tokens=Bounded(0, cfg.tokenizer.vocab_size - 1, (w, n), dtype=torch.long, device=dev),
            window_action=Unbounded((w, alg.n), dtype=action.dtype, device=dev) if alg.kind == "discrete" else window_action,
            frames=Bounded(1, w, (1,), dtype=torch.long, device=dev),
            context=Bounded(0, w, (1,), dtype=torch.long, device=dev),
            shape=(),
        )
        self.observation_spec = state.clone()
        self.state_spec = state.clone()
        self.reward_spec = Unbounded((1,), device=dev)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (1,), dtype=torch.bool, device=dev),
            shape=(),
        )

    @property
    def max_frames(self) -> int:
        return self.model.config.transformer.max_frames

    # ------------------------------------------------------------------ reset
    def context(self, frames: torch.Tensor) -> TensorDict:
        """The start state from real frames ``[*batch, C, 3, H, W]``: pass it to ``reset`` or
        straight to ``rollout(..., tensordict=..., auto_reset=False)``."""
        s = self.model.config.tokenizer.image_size
        if frames.dtype != torch.uint8 or frames.ndim < 4 or tuple(frames.shape[-3:]) != (3, s, s):
            raise ValueError(f"context frames must be uint8 [..., C, 3, {s}, {s}], got {frames.dtype} {tuple(frames.shape)}")
        *batch, c = frames.shape[:-3]
        if c >= self.max_frames:
            raise ValueError(f"{c} context frames leave no room to imagine (max_frames={self.max_frames})")
        frames = frames.to(self.device)
        w, n = self.max_frames, self.model.tokens_per_frame
        tokens = torch.zeros(*batch, w, n, dtype=torch.long, device=self.device)
        tokens[..., w - c :, :] = self.model.encode(frames)
        window_action = torch.zeros(*batch, w, self.model.algebra.n, dtype=self.action_spec.dtype, device=self.device)
        count = torch.full((*batch, 1), c, dtype=torch.long, device=self.device)
        false = torch.zeros((*batch, 1), dtype=torch.bool, device=self.device)
        # done flags included: the result is a valid first step for rollout(auto_reset=False)
        return TensorDict(
            pixels=frames[..., -1, :, :, :], tokens=tokens, window_action=window_action, frames=count,
            context=count.clone(), done=false, terminated=false.clone(), truncated=false.clone(),
            batch_size=batch, device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None or tensordict.get("tokens", None) is None:
            if self.context_source is None:
                raise ValueError(
                    "CoCoWorldModelEnv.reset needs real context frames: pass env.context(frames) with frames "
                    "uint8 [..., C, 3, H, W], or build the env with context_source="
                )
            batch = tensordict.batch_size if tensordict is not None else torch.Size([])
            tensordict = self.context(self.context_source(batch))
        missing = [k for k in _STATE_KEYS if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"reset TensorDict lacks {missing}; build it with env.context(frames)")
        out = tensordict.select(*_STATE_KEYS).clone()
        false = torch.zeros((*out.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    # ------------------------------------------------------------------- step
    def _prefix(self, tokens, window_action, frames, context):
        """The window's valid frames as (context tokens, future tokens, their actions)."""
        w = tokens.shape[1]
        f, c = int(frames[0]), int(context[0])
        if f >= w:  # full: drop the oldest frame to make room for the new one
            f, c = w - 1, max(c - 1, 0)
        valid_tokens = tokens[:, w - f :]
        valid_actions = window_action[:, w - f :]
        return valid_tokens[:, :c], valid_tokens[:, c:], valid_actions[:, c:], f, c

    def _cache_for(self, ctx, fut, fut_actions) -> KVCache:
        """A cache holding exactly (ctx, fut): reuse the env's if it matches, else recompute."""
        tf = self.model.transformer
        if self.use_cache and self._kv is not None:
            cache, held = self._kv
            same = (
                held["ctx"].shape == ctx.shape and held["fut"].shape == fut.shape
                and torch.equal(held["ctx"], ctx) and torch.equal(held["fut"], fut)
                and torch.equal(held["act"], fut_actions)
            )
            if same:
                self.cache_hits += 1
                return cache
        self.cache_misses += 1
        cache = tf.new_cache(ctx.shape[0])
        tf.prefill(ctx, cache, fut_actions, fut)
        return cache

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        action = flat["action"]
        self.model.check_actions(action)
        frames, context = flat["frames"], flat["context"]
        if not ((frames == frames[0]).all() and (context == context[0]).all()):
            raise ValueError("all rows of a step must hold the same number of window frames (reset them together)")
        tokens, window_action = flat["tokens"], flat["window_action"]
        ctx, fut, fut_actions, f, c = self._prefix(tokens, window_action, frames, context)
        if ctx.shape[1] + fut.shape[1] == 0:
            raise ValueError("the window holds no frame to condition on")
        cache = self._cache_for(ctx, fut, fut_actions)
        new, reward, term_logit = self.model.transformer.extend_frame(
            cache, action, f, temperature=self.sample_temperature, top_k=self.sample_top_k, generator=self._generator
        )
        act = action.to(window_action.dtype)
        if self.use_cache:
            self._kv = (cache, {
                "ctx": ctx, "fut": torch.cat([fut, new[:, None]], 1), "act": torch.cat([fut_actions, act[:, None]], 1)
            })
        pixels = VideoTokenizer.to_uint8(self.model.decode(new))
        new_frames = torch.clamp(frames + 1, max=self.max_frames)
        new_context = context if int(frames[0]) < self.max_frames else (context - 1).clamp_min(0)
        terminated = (term_logit > 0) if self.terminate else torch.zeros_like(term_logit, dtype=torch.bool)
        out = TensorDict(
            pixels=pixels,
            tokens=torch.cat([tokens[:, 1:], new[:, None]], 1),
            window_action=torch.cat([window_action[:, 1:], act[:, None]], 1),
            frames=new_frames,
            context=new_context,
            reward=reward.to(torch.float32),
            terminated=terminated,
            truncated=torch.zeros_like(terminated),
            done=terminated.clone(),
            batch_size=flat.batch_size,
            device=self.device,
        )
        return out.reshape(batch) if len(batch) else out.squeeze(0)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._generator.manual_seed(seed)

    def empty_model_cache(self) -> None:
        """Drop the KV cache (the next step recomputes from its window)."""
        self._kv = None

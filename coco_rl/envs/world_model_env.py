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

The window logic is :mod:`coco_rl.models.window`, the same that ``CoCoWorldModel.imagine``
runs, so ``env.rollout`` for ``H`` steps and ``imagine`` for ``H`` frames give the same
tokens for every ``H``. Every row has its own window length: rows reset at different
times (``rollout(..., break_when_any_done=False)``, collectors) are left-padded and
masked, each row imagining exactly what it would alone. A partial reset (TorchRL's
``"_reset"`` entry) refills only the rows being reset: from ``context_source`` when the
env has one, else from the start state (``env.context(frames)``) the TensorDict carries
in those rows; the other rows keep their state.

A key/value cache over the window is kept inside the env. A step whose window is the
cached one extended by the frame it imagined, under unchanged weights (every parameter's
storage and ``_version``, which optimiser steps and ``load_state_dict`` bump), extends
the cache; any other step (a new rollout, a planner's fresh candidates, a reset row, a
window that slid past ``max_frames``, a weight update) recomputes from the window the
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
from ..frames import to_uint8
from ..models.window import FrameWindow, WindowImaginer, unique_rows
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
        share_prefixes: rows with the same window are prefilled once, and under greedy
            decoding rows with the same window and action are imagined (and decoded to
            pixels) once (:class:`~coco_rl.models.window.WindowImaginer`): a planner's
            candidates share their context and common first actions. Results are the same
            either way.
        terminate: end episodes where the termination head says so (``sigmoid > 0.5``).
        context_source: optional callable ``batch_size -> frames [*batch, C, 3, H, W]``
            of real frames used when ``reset`` is called without context (collectors),
            and for the rows a partial reset (``"_reset"``) refills, called with
            ``torch.Size([n])`` for ``n`` such rows.

    Examples:
        >>> import torch
        >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
        >>> source = lambda batch: torch.randint(0, 256, (*batch, 1, 3, 64, 64), dtype=torch.uint8)
        >>> env = CoCoWorldModelEnv(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=4)), context_source=source)
        >>> state = env.rollout(2, tensordict=env.context(source(torch.Size([3]))), auto_reset=False)[:, -1]["next"]
        >>> state["_reset"] = torch.tensor([[False], [True], [False]])
        >>> env.reset(state)["frames"].flatten().tolist()   # row 1 restarts from one real frame
        [3, 1, 3]
    """

    def __init__(
        self,
        ckpt: str | os.PathLike | CoCoWorldModel,
        *,
        device: torch.device | str | None = None,
        temperature: float = 0.0,
        top_k: int | None = None,
        use_cache: bool = True,
        share_prefixes: bool = True,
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
        self._imaginer = WindowImaginer(self.model.transformer, share=share_prefixes)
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
        if c < 1:
            raise ValueError(f"context frames {tuple(frames.shape)} hold no frame (C = 0)")
        frames = frames.to(self.device)
        tokens = self.model.encode(frames).reshape(-1, c, self.model.tokens_per_frame)
        window = FrameWindow.start(tokens, self.max_frames, self.model.algebra.n, self.action_spec.dtype)
        false = torch.zeros((*batch, 1), dtype=torch.bool, device=self.device)
        # done flags included: the result is a valid first step for rollout(auto_reset=False)
        return TensorDict(
            pixels=frames[..., -1, :, :, :], done=false, terminated=false.clone(), truncated=false.clone(),
            **self._window_entries(window, batch), batch_size=batch, device=self.device,
        )

    def _window_entries(self, window: FrameWindow, batch) -> dict[str, torch.Tensor]:
        w = self.max_frames
        return dict(
            tokens=window.tokens.reshape(*batch, w, -1), window_action=window.actions.reshape(*batch, w, -1),
            frames=window.frames.reshape(*batch, 1), context=window.context.reshape(*batch, 1),
        )

    def _fresh(self, batch: torch.Size) -> TensorDict:
        if self.context_source is None:
            raise ValueError(
                "CoCoWorldModelEnv.reset needs real context frames: pass env.context(frames) with frames "
                "uint8 [..., C, 3, H, W], or build the env with context_source="
            )
        return self.context(self.context_source(batch)).select(*_STATE_KEYS)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else torch.Size([])
        given = tensordict is not None and tensordict.get("tokens", None) is not None
        if given:
            missing = [k for k in _STATE_KEYS if tensordict.get(k, None) is None]
            if missing:
                raise KeyError(f"reset TensorDict lacks {missing}; build it with env.context(frames)")
        mask = None if tensordict is None else tensordict.get("_reset", None)
        rows = None if mask is None else mask.to(self.device).reshape(batch)
        if rows is None or bool(rows.all()) or not bool(rows.any()):
            out = tensordict.select(*_STATE_KEYS).to(self.device).clone() if given else self._fresh(batch)
        elif self.context_source is not None:
            # partial reset: only the rows being reset draw new context; the others keep their
            # state (a copy of a fresh row stands in where TorchRL hid it: EnvBase.reset restores it)
            fresh = self._fresh(torch.Size([int(rows.sum())]))
            out = tensordict.select(*_STATE_KEYS).to(self.device).clone() if given else fresh[0].expand(batch).clone()
            out[rows] = fresh
        elif given:
            out = tensordict.select(*_STATE_KEYS).to(self.device).clone()
            imagined = rows & (out["frames"] != out["context"]).reshape(batch)
            if bool(imagined.any()):
                raise ValueError(
                    f"rows {imagined.nonzero().flatten().tolist()} are being reset ('_reset') but carry imagined "
                    "frames and the env has no context_source: write env.context(frames) into them, or build the "
                    "env with context_source="
                )
        else:
            out = self._fresh(batch)  # raises: nowhere to take context frames from
        false = torch.zeros((*out.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    # ------------------------------------------------------------------- step
    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = (tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)).to(self.device)
        action = flat["action"]
        self.model.check_actions(action)
        window = FrameWindow(flat["tokens"], flat["window_action"], flat["frames"][:, 0], flat["context"][:, 0])
        new, reward, term_logit, window = self._imaginer.step(
            window, action, cache="full" if self.use_cache else "frame",
            temperature=self.sample_temperature, top_k=self.sample_top_k, generator=self._generator,
        )
        groups = unique_rows(new) if self._imaginer.share else None
        if groups is None:
            pixels = to_uint8(self.model.decode(new))
        else:  # equal tokens decode to equal frames: decode each distinct frame once
            first, rows = groups
            pixels = to_uint8(self.model.decode(new[first]))[rows]
        terminated = (term_logit > 0) if self.terminate else torch.zeros_like(term_logit, dtype=torch.bool)
        out = TensorDict(
            pixels=pixels,
            **self._window_entries(window, flat.batch_size),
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
        self._imaginer.clear()

    @property
    def cache_hits(self) -> int:
        """Steps that extended the held KV cache."""
        return self._imaginer.hits

    @cache_hits.setter
    def cache_hits(self, value: int) -> None:
        self._imaginer.hits = value

    @property
    def rows_computed(self) -> tuple[int, int]:
        """``(rows imagined by the transformer, rows asked for)`` since the env was built:
        the second exceeds the first by what shared prefixes saved."""
        return self._imaginer.rows_computed, self._imaginer.rows_requested

    @property
    def cache_misses(self) -> int:
        """Steps that recomputed from the window."""
        return self._imaginer.misses

    @cache_misses.setter
    def cache_misses(self, value: int) -> None:
        self._imaginer.misses = value

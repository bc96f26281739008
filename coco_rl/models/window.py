"""The sliding frame window of imagination, shared by ``TransformerTrunk.generate`` (hence
``CoCoWorldModel.imagine``) and ``CoCoWorldModelEnv``, so that "imagine ``H`` frames" and
"``env.rollout`` for ``H`` steps" give the same tokens for every ``H``.

A :class:`FrameWindow` holds up to ``max_frames`` frames per row, right-aligned: row ``b``'s
frames are the last ``frames[b]`` rows of ``tokens [B, W, N]``, the first ``context[b]`` of
them real context frames, the rest imagined, each beside the action that led to it in
``actions [B, W, A]``. Before each new frame a full row drops its oldest frame (and, while
it lasts, one context frame): the window slides one frame at a time.

Rows may hold different numbers of frames (a row reset mid-rollout). Shorter rows are
left-padded, the padding is masked out of attention, and each row's frames keep the
positions ``0 .. frames[b] - 1`` they would have alone, so a row's imagination does not
depend on its neighbours.

:class:`WindowImaginer` steps windows through the transformer and keeps one KV cache across
steps, keyed on the window prefix and on the transformer's parameter versions.

Examples:
    >>> import torch
    >>> from coco_rl.models import TransformerConfig, WorldTransformer
    >>> from coco_rl.models.window import FrameWindow, WindowImaginer
    >>> net = WorldTransformer(TransformerConfig.tiny(vocab_size=50, tokens_per_frame=4, max_frames=3)).eval()
    >>> win = FrameWindow.start(torch.randint(0, 50, (2, 1, 4)), max_frames=3, action_dim=4, action_dtype=torch.long)
    >>> imaginer = WindowImaginer(net)
    >>> act = torch.nn.functional.one_hot(torch.tensor([0, 3]), 4)
    >>> for _ in range(4):                       # past max_frames: the window slides
    ...     new, reward, term, win = imaginer.step(win, act)
    >>> new.shape, win.frames.tolist(), win.context.tolist()
    (torch.Size([2, 4]), [3, 3], [0, 0])
    >>> imaginer.hits, imaginer.misses          # the cache follows until the window is full
    (1, 3)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch

if TYPE_CHECKING:
    from .blocks import KVCache
    from .trunk import TransformerTrunk

__all__ = ["FrameWindow", "WindowImaginer", "unique_rows"]

CacheMode = Literal["full", "frame", "none"]


@dataclass(frozen=True)
class FrameWindow:
    """Per-row frame windows (see the module docstring); never modified in place."""

    tokens: torch.Tensor
    """``[B, W, N]`` int64: row ``b``'s frames are the last ``frames[b]`` rows."""
    actions: torch.Tensor
    """``[B, W, A]``: the action that led to each frame (unused for context frames)."""
    frames: torch.Tensor
    """``[B]`` int64: how many rows of the window are valid."""
    context: torch.Tensor
    """``[B]`` int64: how many of those are real context frames (they come first)."""

    @classmethod
    def start(cls, context: torch.Tensor, max_frames: int, action_dim: int, action_dtype: torch.dtype) -> "FrameWindow":
        """The window of context tokens ``[B, C, N]`` before anything is imagined."""
        b, c, n = context.shape
        if c >= max_frames:
            raise ValueError(f"{c} context frames leave no room to imagine (max_frames={max_frames})")
        tokens = context.new_zeros(b, max_frames, n)
        tokens[:, max_frames - c :] = context
        actions = torch.zeros(b, max_frames, action_dim, dtype=action_dtype, device=context.device)
        count = torch.full((b,), c, dtype=torch.long, device=context.device)
        return cls(tokens, actions, count, count.clone())

    @property
    def max_frames(self) -> int:
        return self.tokens.shape[1]

    def _slid(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``frames [B]``, ``context [B]`` once full rows dropped their oldest frame (and,
        while it lasts, one context frame): the one sliding rule of :meth:`prefix` and :meth:`push`."""
        full = self.frames >= self.max_frames
        frames = torch.where(full, self.max_frames - 1, self.frames)
        context = torch.where(full, (self.context - 1).clamp_min(0), self.context).minimum(frames)
        return frames, context

    def prefix(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the next frame is conditioned on, after full rows dropped their oldest frame:
        ``tokens [B, F, N]``, ``actions [B, F, A]``, ``frames [B]``, ``context [B]`` with
        ``F = max(frames)``. Fresh tensors (the KV cache keys on them) with padding zeroed,
        so the same frames always give the same prefix."""
        w = self.max_frames
        frames, context = self._slid()
        f = int(frames.max())
        if f < 1 or int(frames.min()) < 1:
            raise ValueError(f"the window holds no frame to condition on (frames per row: {self.frames.tolist()})")
        tokens, actions = self.tokens[:, w - f :], self.actions[:, w - f :]
        if bool((frames == f).all()):
            return tokens.clone(), actions.clone(), frames, context
        pad = torch.arange(f, device=frames.device)[None, :] < (f - frames)[:, None]  # (B, F)
        return tokens.masked_fill(pad[..., None], 0), actions.masked_fill(pad[..., None], 0), frames, context

    def push(self, new: torch.Tensor, action: torch.Tensor) -> "FrameWindow":
        """The window after frame ``new [B, N]`` was imagined under ``action [B, A]``."""
        frames, context = self._slid()
        return FrameWindow(
            torch.cat([self.tokens[:, 1:], new[:, None]], 1),
            torch.cat([self.actions[:, 1:], action.to(self.actions.dtype)[:, None]], 1),
            frames + 1,
            context,
        )


def unique_rows(*parts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Group identical rows: ``parts`` are tensors ``[R, ...]`` read together as one row
    each. Returns ``(first [U], inverse [R])`` (the first row of each group, and each row's
    group, so ``rows[first][inverse]`` are ``rows``), or ``None`` when every row is distinct.

    Examples:
        >>> import torch
        >>> first, inverse = unique_rows(torch.tensor([[1, 2], [3, 4], [1, 2]]), torch.tensor([0, 1, 0]))
        >>> first.tolist(), inverse.tolist()
        ([0, 1], [0, 1, 0])
        >>> unique_rows(torch.tensor([[1], [2]])) is None
        True
    """
    r = parts[0].shape[0]
    # float64 holds every token id, action index and float32 action exactly
    flat = torch.cat([p.reshape(r, -1).to(torch.float64) for p in parts], 1)
    uniq, inverse = torch.unique(flat, dim=0, return_inverse=True)
    if len(uniq) == r:
        return None
    rows = torch.arange(r, device=flat.device)
    first = torch.full((len(uniq),), r, dtype=torch.long, device=flat.device).scatter_reduce_(0, inverse, rows, "amin")
    return first, inverse


def _weights_version(module: torch.nn.Module) -> tuple[tuple[int, int], ...]:
    # every in-place update (optimiser step, load_state_dict, p.add_) bumps _version; a moved
    # or re-created parameter has a new storage
    return tuple((p.data_ptr(), p._version) for p in module.parameters())


class WindowImaginer:
    """Imagines one frame per :meth:`step`, keeping the KV cache between steps.

    A step reuses the held cache only when its window prefix is exactly the held one
    extended by the frame the held step imagined, and the transformer's parameters have not
    changed since (their storages and ``_version`` counters); any other step recomputes
    from the window, so results never depend on the cache. Windows that slide (full rows)
    shift every position and always recompute.

    Shared prefixes (``share=True``). A planner's candidates start from one context, and
    discrete candidates share their first actions: rows with the same window prefix are
    prefilled once, and under greedy decoding (``temperature=0``, where equal inputs give
    equal frames) rows with the same prefix *and* action are stepped once; the cache then
    holds one row per distinct history and every row reads its own (``rows_computed`` counts
    the rows that ran through the transformer, ``rows_requested`` those asked for). Sampled
    steps run every row, since equal rows must draw independent frames. The results are the
    same as with ``share=False`` (a test).

    Args:
        transformer: the world transformer (:func:`~coco_rl.models.make_transformer`).
        share: prefill identical prefixes once and step identical greedy rows once.
    """

    def __init__(self, transformer: "TransformerTrunk", share: bool = True):
        self.transformer = transformer
        self.share = share
        # (cache, key of every requested row, the cache row of each requested row or None)
        self._held: tuple["KVCache", tuple, torch.Tensor | None] | None = None
        self.hits = 0
        self.misses = 0
        self.rows_computed = 0
        self.rows_requested = 0

    def clear(self) -> None:
        """Drop the held cache (the next step recomputes)."""
        self._held = None

    def _lookup(self, key: tuple) -> tuple["KVCache", torch.Tensor | None] | None:
        if self._held is None:
            return None
        cache, held, rows = self._held
        if held[4] != key[4]:
            return None
        for a, b in zip(held[:4], key[:4]):
            if a.shape != b.shape or not torch.equal(a, b):
                return None
        return cache, rows

    def _prefill(self, tokens, actions, frames, context) -> tuple["KVCache", torch.Tensor | None]:
        """A cache of the window prefix: one row per distinct prefix when sharing."""
        tf = self.transformer
        groups = unique_rows(tokens, actions, frames, context) if self.share else None
        if groups is None:
            kv = tf.new_cache(tokens.shape[0])
            tf.prefill_window(tokens, actions, frames, context, kv)
            return kv, None
        first, rows = groups
        kv = tf.new_cache(len(first))
        tf.prefill_window(tokens[first], actions[first], frames[first], context[first], kv)
        return kv, rows

    @torch.no_grad()
    def step(
        self,
        window: FrameWindow,
        action: torch.Tensor,
        *,
        cache: CacheMode = "full",
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, FrameWindow]:
        """Imagine the next frame of every row under ``action [B, A]``.

        ``cache``: ``"full"`` reuses the held KV cache where it matches; ``"frame"``
        recomputes the window's prefix, then caches within the frame; ``"none"`` recomputes
        the whole sequence for every token (the reference, never shared).

        Returns ``(tokens [B, N], reward [B, 1], termination_logit [B, 1], next window)``.
        """
        if cache not in ("full", "frame", "none"):
            raise ValueError(f"cache must be 'full', 'frame' or 'none', got {cache!r}")
        tf = self.transformer
        tokens, actions, frames, context = window.prefix()
        action = action.to(actions.dtype)  # the frame is embedded as the window will hold it
        b = tokens.shape[0]
        index = int(frames[0]) if bool((frames == frames[0]).all()) else frames
        pick = dict(temperature=temperature, top_k=top_k, generator=generator)
        self.rows_requested += b
        if cache == "none":
            self._held = None
            self.rows_computed += b
            new, reward, term = tf.frame_uncached(tokens, actions, frames, context, action, **pick)
            return new, reward, term, window.push(new, action)
        version = _weights_version(tf) if cache == "full" else None
        found = self._lookup((tokens, actions, frames, context, version)) if cache == "full" else None
        if found is None:
            self.misses += 1
            self._held = None  # free it before allocating the next one
            kv, rows = self._prefill(tokens, actions, frames, context)
        else:
            self.hits += 1
            kv, rows = found
        # the rows this step runs: one per distinct (cache row, action) under greedy decoding;
        # sampled rows each draw their own frame
        history = rows if rows is not None else torch.arange(b, device=tokens.device)
        groups = unique_rows(history, action) if self.share and temperature == 0 else None
        if groups is None:
            if rows is not None:
                kv.reorder(rows)
            self.rows_computed += b
            new, reward, term = tf.extend_frame(kv, action, index, **pick)
            held_rows = None
        else:
            first, held_rows = groups
            kv.reorder(history[first])
            self.rows_computed += len(first)
            step_index = index if isinstance(index, int) else index[first]
            new, reward, term = (z[held_rows] for z in tf.extend_frame(kv, action[first], step_index, **pick))
        if cache == "full":
            key = (torch.cat([tokens, new[:, None]], 1), torch.cat([actions, action[:, None]], 1), frames + 1, context, version)
            self._held = (kv, key, held_rows)
        return new, reward, term, window.push(new, action)

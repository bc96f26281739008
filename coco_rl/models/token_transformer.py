"""Token decoding: one token per forward pass, the layout iVideoGPT generates with, kept as
the same-factorisation reference of the imagination benchmark
(``benchmarks/imagination_throughput.py`` against ``benchmarks/peer_ivideogpt.py``).

Each frame is a start-of-frame slot and its ``N`` tokens::

    [SOF_0][z_0,0 .. z_0,N-1] [SOF_1][z_1,0 ..] ... [SOF_f = sof + emb(a_{f-1})][z_f,0 ..] ...

Attention is causal token by token. The output at ``SOF_f`` predicts ``z_f,0`` and the
output at ``z_f,j`` predicts ``z_f,j+1``; the reward and termination heads read the output
at ``z_f,N-1`` (it saw the whole frame). Generating a frame takes ``N + 1`` passes.
Checkpoints written before ``decoding`` existed are token-decoded and load as such.

Examples:
    >>> import torch
    >>> from coco_rl.models.transformer import TransformerConfig, make_transformer
    >>> cfg = TransformerConfig.tiny(vocab_size=100, tokens_per_frame=4, action_dim=3, decoding="token")
    >>> net = make_transformer(cfg)
    >>> type(net).__name__, net.config.frame_len                  # a start-of-frame slot per frame
    ('TokenTransformer', 5)
    >>> ctx = torch.randint(0, 100, (2, 1, 4))
    >>> act = torch.nn.functional.one_hot(torch.randint(0, 3, (2, 3)), 3)
    >>> net(ctx, act, torch.randint(0, 100, (2, 3, 4)))["logits"].shape
    torch.Size([2, 3, 4, 100])
    >>> net.generate(ctx, act)["tokens"].shape                    # N + 1 passes per frame, KV cache
    torch.Size([2, 3, 4])
"""

from __future__ import annotations

import torch

from .blocks import KVCache
from .trunk import Pick, TransformerTrunk

__all__ = ["TokenTransformer"]


class TokenTransformer(TransformerTrunk):
    """The world transformer under token decoding (``TransformerConfig.decoding="token"``)."""

    decoding = "token"
    _group = 1  # every token is its own causal group

    # ------------------------------------------------------------- embeddings
    def _sof(self, frame_index: int | torch.Tensor, action_emb: torch.Tensor | None, batch: int) -> torch.Tensor:
        """Start-of-frame embedding ``[B, 1, D]`` (with its position; ``frame_index`` an int
        or one index per row ``[B]``)."""
        pos = self.frame_emb.weight[frame_index] + self.slot_emb.weight[0]
        if action_emb is None:
            base = (self.sof_context + pos).expand(batch, -1)
        else:
            base = self.sof_future + pos + action_emb
        return base.unsqueeze(1)

    def _token(self, tokens: torch.Tensor, frame_index: int | torch.Tensor, j: int) -> torch.Tensor:
        """Token ``j`` ``[B]`` of frame ``frame_index`` -> ``[B, 1, D]`` (slot ``j + 1``)."""
        pos = self.frame_emb.weight[frame_index] + self.slot_emb.weight[j + 1]
        return (self.tok_emb(tokens) + pos).unsqueeze(1)

    def embed_sequence(self, context: torch.Tensor, actions: torch.Tensor | None, future: torch.Tensor | None) -> torch.Tensor:
        """Token decoding: the whole teacher-forced sequence ``[B, F * (N + 1), D]`` (``F = C + K``)."""
        b, c, n = context.shape
        k = 0 if future is None else future.shape[1]
        if c + k > self.config.max_frames:
            raise ValueError(f"{c} context + {k} future frames exceed max_frames={self.config.max_frames}")
        frames = context if future is None else torch.cat([context, future], 1)  # (B, F, N)
        f = frames.shape[1]
        pos = self.frame_emb.weight[:f, None] + self.slot_emb.weight[None, 1:]  # (F, N, D)
        tok = self.tok_emb(frames) + pos  # (B, F, N, D)
        sof = (self.sof_context + self.frame_emb.weight[:f] + self.slot_emb.weight[0]).expand(b, f, -1).clone()
        if k:
            sof[:, c:] = self.sof_future + self.frame_emb.weight[c:f] + self.slot_emb.weight[0] + self.embed_actions(actions)
        return torch.cat([sof.unsqueeze(2), tok], 2).flatten(1, 2)

    def embed_window(
        self, tokens: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """A left-padded window (:class:`~coco_rl.models.window.FrameWindow` prefix):
        ``tokens [B, F, N]``, ``actions [B, F, A]``, row ``b`` valid in its last
        ``frames[b]`` frames, the first ``context[b]`` of them context.

        Returns the sequence ``[B, F * (N + 1), D]`` and its key mask ``[B, F * (N + 1)]``
        (``None`` when no row is padded). Each row's frames get the positions they would
        have alone.
        """
        b, f, n = tokens.shape
        c0 = int(context[0])
        if bool((frames == f).all()) and bool((context == c0).all()):
            return self.embed_sequence(tokens[:, :c0], actions[:, c0:], tokens[:, c0:]), None
        index = torch.arange(f, device=tokens.device)[None, :] - (f - frames)[:, None]  # (B, F) frame positions
        real = index >= 0
        index = index.clamp_min(0)
        is_context = (index < context[:, None])[..., None]
        pos = self.frame_emb(index)  # (B, F, D)
        # same order of additions as embed_sequence: a row alone gets bit-identical embeddings
        tok = self.tok_emb(tokens) + (pos[:, :, None] + self.slot_emb.weight[None, None, 1:])
        sof = torch.where(
            is_context,
            self.sof_context + pos + self.slot_emb.weight[0],
            self.sof_future + pos + self.slot_emb.weight[0] + self.embed_actions(actions),
        )
        x = torch.cat([sof.unsqueeze(2), tok], 2).flatten(1, 2)
        if bool(real.all()):
            return x, None
        return x, real[:, :, None].expand(b, f, n + 1).flatten(1)

    # ---------------------------------------------------------------- layout
    def _teacher_forced(self, context, actions, future):
        b, c, n = context.shape
        k = future.shape[1]
        h = self._run(self.embed_sequence(context, actions, future))
        h = h.view(b, c + k, n + 1, -1)[:, c:]  # (B, K, N+1, D) future frames
        # slot j predicts token j; the last slot saw the whole frame
        return h[:, :, :n], h[:, :, n], None

    def _prefill(self, tokens, actions, frames, context, cache: KVCache) -> None:
        x, key_valid = self.embed_window(tokens, actions, frames, context)
        self._run(x, cache, key_valid)

    def _extend(self, cache: KVCache, action, frame_index, pick: Pick):
        b, n = cache.batch, self.config.tokens_per_frame
        x = self._sof(frame_index, self.embed_actions(action[:, None])[:, 0], b)
        out = []
        for j in range(n):
            h = self._run(x, cache)[:, -1]
            tok = self._choose(self.logits(h), *pick)
            out.append(tok)
            x = self._token(tok, frame_index, j)
        h = self._run(x, cache)[:, -1]  # the last token: reward and termination read it
        return torch.stack(out, 1), self.reward_head(h), self.termination_head(h)

    def _uncached(self, tokens, actions, frames, context, action, pick: Pick):
        b, f, n = tokens.shape
        seq_actions = torch.cat([actions, action[:, None]], 1)
        partial = torch.zeros(b, n, dtype=torch.long, device=tokens.device)
        for j in range(n):
            x, key_valid = self.embed_window(torch.cat([tokens, partial[:, None]], 1), seq_actions, frames + 1, context)
            # keep only the positions up to the slot that predicts token j
            length = f * (n + 1) + 1 + j
            h = self._run(x[:, :length], key_valid=None if key_valid is None else key_valid[:, :length])[:, -1]
            partial = partial.clone()
            partial[:, j] = self._choose(self.logits(h), *pick)
        x, key_valid = self.embed_window(torch.cat([tokens, partial[:, None]], 1), seq_actions, frames + 1, context)
        h = self._run(x, key_valid=key_valid)[:, -1]
        return partial, self.reward_head(h), self.termination_head(h)

"""iVideoGPT's generation scheme on a Hugging Face ``LlamaForCausalLM``: the peer that
``imagination_throughput.py`` compares our imagination against.

Same layers, width, heads and vocabulary as our transformer at a preset, and the same token
layout: ``N = tokens_per_frame`` tokens per frame, each frame preceded by one start-of-frame
embedding (a learned vector; a future frame adds its action's embedding). Generation calls
``model.generate(inputs_embeds=prefix, ...)`` once per future frame, where ``prefix`` is the
embedding sequence of everything so far: the whole prefix is re-encoded for every frame and
only the tokens within a frame use the KV cache. The new ``N`` ids are embedded with the
model's input embedding to build the next frame's prefix.

The MLP is matched in multiply-adds: ours is two matrices ``d x 4d`` (``8 d^2`` per token),
Llama's is gated, three matrices ``d x I``, so the peer's ``I = round(8 d / 3)``
(:func:`matched_intermediate_size`; 341 at width 128, 0.1% fewer). What still differs: our
frame-decoding MLP adds a depthwise 3x3 convolution on its ``4d`` hidden channels (``36 d``
per token, 3.5% of the MLP at width 128), our norms are LayerNorm and Llama's RMSNorm, our
positions are learned and Llama's rotary.

Needs ``transformers`` (``pip install -e ".[bench]"``); it is imported when a peer is built.

Example::

    cfg = TransformerConfig.tiny(vocab_size=64, tokens_per_frame=4, max_frames=3)
    peer = IVideoGPTPeer(cfg, n_actions=4).eval()
    ctx = torch.randint(0, 64, (2, 1, 4))                               # (B, C, N)
    act = torch.nn.functional.one_hot(torch.randint(0, 4, (2, 2)), 4)   # (B, K, A)
    peer.imagine(ctx, act, seed=0).shape                                # (B, K, N) = (2, 2, 4)
"""

from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["IVideoGPTPeer", "import_transformers", "matched_intermediate_size"]

INSTALL_HINT = 'the iVideoGPT peer needs Hugging Face transformers: pip install -e ".[bench]"'


def import_transformers():
    """``transformers``, or an ImportError that names the ``bench`` extra."""
    try:
        import transformers
    except ImportError as err:
        raise ImportError(f"{INSTALL_HINT} ({err})") from err
    return transformers


def matched_intermediate_size(d: int) -> int:
    """Llama's MLP width whose three ``d x I`` matrices do our two ``d x 4d`` matrices' work.

    Examples:
        >>> matched_intermediate_size(128), matched_intermediate_size(768)
        (341, 2048)
    """
    return round(8 * d / 3)


class IVideoGPTPeer(nn.Module):
    """A random-init ``LlamaForCausalLM`` sized like ``tf_config``
    (:class:`~coco_rl.models.transformer.TransformerConfig`; the MLP matched in multiply-adds),
    plus a start-of-frame vector and an action embedding ``nn.Embedding(n_actions, d)``."""

    def __init__(self, tf_config, n_actions: int):
        super().__init__()
        transformers = import_transformers()
        d = tf_config.n_embd
        self.tokens_per_frame = tf_config.tokens_per_frame
        self.vocab_size = tf_config.vocab_size
        self.max_frames = tf_config.max_frames
        config = transformers.LlamaConfig(
            vocab_size=tf_config.vocab_size,
            hidden_size=d,
            intermediate_size=matched_intermediate_size(d),
            num_hidden_layers=tf_config.n_layer,
            num_attention_heads=tf_config.n_head,
            num_key_value_heads=tf_config.n_head,
            max_position_embeddings=tf_config.max_frames * (tf_config.tokens_per_frame + 1),
            # no special tokens: every id is a frame code (Llama's defaults, bos 1 / eos 2,
            # would let min_new_tokens mask code 2 out of the sampling)
            bos_token_id=None,
            eos_token_id=None,
        )
        self.llm = transformers.LlamaForCausalLM(config)
        self.llm.generation_config.bos_token_id = None
        self.llm.generation_config.eos_token_id = None
        self.sof = nn.Parameter(torch.randn(d) * 0.02)
        self.action_emb = nn.Embedding(n_actions, d)
        nn.init.normal_(self.action_emb.weight, std=0.02)

    def embed_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token ids ``[B, T]`` -> ``[B, T, D]`` with the model's input embedding."""
        return self.llm.get_input_embeddings()(tokens)

    def context_embeds(self, context_tokens: torch.Tensor) -> torch.Tensor:
        """``[B, C, N]`` -> ``[B, C * (N + 1), D]``: each frame as ``[SOF][z_0 .. z_N-1]``."""
        b, c, n = context_tokens.shape
        tok = self.embed_tokens(context_tokens)  # (B, C, N, D)
        sof = self.sof.expand(b, c, 1, -1)
        return torch.cat([sof, tok], 2).flatten(1, 2)

    def frame_sof(self, action_onehot: torch.Tensor) -> torch.Tensor:
        """The start-of-frame of a future frame under ``action_onehot [B, A]`` -> ``[B, 1, D]``."""
        return (self.sof + self.action_emb(action_onehot.argmax(-1)))[:, None]

    @torch.no_grad()
    def imagine(
        self,
        context_tokens: torch.Tensor,
        actions_onehot: torch.Tensor,
        *,
        top_k: int | None = 100,
        temperature: float = 1.0,
        seed: int | None = None,
    ) -> torch.Tensor:
        """``K = actions_onehot.shape[1]`` frames after ``context_tokens [B, C, N]`` (int64)
        -> tokens ``[B, K, N]``. Samples from the ``top_k`` at ``temperature`` (greedy when
        ``temperature <= 0``); ``seed`` seeds the sampling without touching the global RNG."""
        if context_tokens.ndim != 3 or context_tokens.dtype != torch.long or context_tokens.shape[2] != self.tokens_per_frame:
            raise ValueError(
                f"context tokens must be int64 [B, C, {self.tokens_per_frame}], got {context_tokens.dtype} {tuple(context_tokens.shape)}"
            )
        b, c, n = context_tokens.shape
        if actions_onehot.ndim != 3 or actions_onehot.shape[0] != b:
            raise ValueError(f"actions must be [B, K, A] with B={b}, got {tuple(actions_onehot.shape)}")
        k = actions_onehot.shape[1]
        if c + k > self.max_frames:
            raise ValueError(f"{c} context + {k} future frames exceed max_frames={self.max_frames}")
        if seed is None:
            return self._imagine(context_tokens, actions_onehot, top_k, temperature)
        device = context_tokens.device
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(seed)
            return self._imagine(context_tokens, actions_onehot, top_k, temperature)

    def _imagine(self, context_tokens, actions_onehot, top_k, temperature) -> torch.Tensor:
        b, _, n = context_tokens.shape
        if temperature > 0:
            sampling = {"do_sample": True, "temperature": temperature, "top_k": top_k}
        else:
            sampling = {"do_sample": False}
        prefix = self.context_embeds(context_tokens)
        frames = []
        for f in range(actions_onehot.shape[1]):
            prefix = torch.cat([prefix, self.frame_sof(actions_onehot[:, f])], 1)
            new = self.llm.generate(
                inputs_embeds=prefix,
                attention_mask=torch.ones(prefix.shape[:2], dtype=torch.long, device=prefix.device),
                max_new_tokens=n,
                min_new_tokens=n,
                pad_token_id=0,
                eos_token_id=None,
                use_cache=True,
                **sampling,
            )
            # decoder-only + inputs_embeds only: generate returns just the new ids
            if new.shape != (b, n):
                raise RuntimeError(f"generate returned {tuple(new.shape)}, expected {(b, n)} new tokens")
            frames.append(new)
            prefix = torch.cat([prefix, self.embed_tokens(new)], 1)
        return torch.stack(frames, 1)

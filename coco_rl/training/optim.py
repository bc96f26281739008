"""AdamW parameter groups: weight decay on the weights of linear maps only.

Decay pulls a parameter towards zero. That is the intended prior for the matrices of linear
maps (attention, MLP, output heads), but not for the scale and shift of a layer norm (zero
scale silences the layer), biases, or embeddings (token, position, start-of-frame and
action embeddings: a decayed action embedding drifts towards an action-blind model, the
failure this library measures). The continuous action embedding is an ``nn.Linear`` and
is still an embedding, so it is named explicitly. The depthwise 3x3 kernels of frame
decoding's grid convolution (nine weights per channel, a local filter rather than a
linear map between features) are not decayed either.
"""

from __future__ import annotations

from torch import nn

__all__ = ["decay_param_groups", "NO_DECAY_MODULES"]

NO_DECAY_MODULES = ("action_emb",)
"""Submodule names that embed although they are ``nn.Linear`` (continuous actions)."""


def decay_param_groups(module: nn.Module, weight_decay: float) -> list[dict]:
    """``[{"params": decayed, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0}]``
    for ``torch.optim.AdamW``: decayed are the ``weight`` of every ``nn.Linear`` submodule
    not in :data:`NO_DECAY_MODULES`; every other parameter is in the second group.

    Examples:
        >>> import torch
        >>> net = nn.Sequential(nn.Embedding(10, 4), nn.Linear(4, 3), nn.LayerNorm(3))
        >>> [sum(p.numel() for p in g["params"]) for g in decay_param_groups(net, 0.1)]  # [4*3, 10*4 + 3 + 3 + 3]
        [12, 49]
        >>> opt = torch.optim.AdamW(decay_param_groups(net, 0.1))
        >>> [g["weight_decay"] for g in opt.param_groups]
        [0.1, 0.0]
    """
    decay: list[nn.Parameter] = []
    seen: set[int] = set()
    for name, sub in module.named_modules():
        if isinstance(sub, nn.Linear) and name.rsplit(".", 1)[-1] not in NO_DECAY_MODULES and sub.weight.requires_grad:
            if id(sub.weight) not in seen:
                decay.append(sub.weight)
                seen.add(id(sub.weight))
    rest = [p for p in module.parameters() if p.requires_grad and id(p) not in seen]
    return [{"params": decay, "weight_decay": weight_decay, "name": "decay"},
            {"params": rest, "weight_decay": 0.0, "name": "no_decay"}]

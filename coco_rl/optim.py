"""How parameters are optimised: the one update step of each model part, its learning-rate
schedules and AdamW's parameter groups.

:class:`Updater` holds a loss module, its optimiser, a schedule and a gradient clip, and
:meth:`Updater.update` takes one batch through one step: the schedule's learning rate for
this step, the loss's ``set_step`` (the counterfactual ramp), the forward pass, the sum of
the ``loss_*`` entries, backward, the cross-rank gradient average, the clip, the optimiser
step. It returns the loss's output, detached (``loss_*`` and diagnostics, plus ``grad_norm``
where it clips). :class:`WorldModelUpdater` (the transformer: AdamW with
:func:`decay_param_groups`, the gradient norm clipped at 1) and :class:`TokenizerUpdater`
(the tokenizer or a part of it: AdamW without decay, no clip) are the two the library
trains with: the main job (:mod:`coco_rl.training.trainer`), decoder refinement
(:mod:`coco_rl.training.decoder`), MBPO (:class:`~coco_rl.rl.WorldModelLearner`) and the
benchmarks that time or score those steps all call them.

Weight decay pulls a parameter towards zero. That is the intended prior for the matrices of
linear maps (attention, MLP, output heads), but not for the scale and shift of a layer norm
(zero scale silences the layer), biases, or embeddings (token, position, start-of-frame and
action embeddings: a decayed action embedding drifts towards an action-blind model, the
failure this library measures). The continuous action embedding is an ``nn.Linear`` and is
still an embedding, so it is named explicitly. The depthwise 3x3 kernels of frame decoding's
grid convolution (nine weights per channel, a local filter rather than a linear map between
features) are not decayed either.

Examples:
    >>> import functools, torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.models.tokenizer import TokenizerConfig, VideoTokenizer
    >>> from coco_rl.objectives import TokenizerLoss
    >>> _ = torch.manual_seed(0)
    >>> tok = VideoTokenizer(TokenizerConfig.tiny())
    >>> schedule = functools.partial(warmup_cosine, total=10, peak=1e-3, warmup=2)
    >>> updater = TokenizerUpdater(TokenizerLoss(tok), lr=1e-3, schedule=schedule)
    >>> out = updater.update(TensorDict(pixels=torch.zeros(2, 3, 64, 64, dtype=torch.uint8), batch_size=[2]))
    >>> sorted(out.keys()), updater.step, updater.optimizer.param_groups[0]["lr"]   # step 0 of the warm-up
    (['loss_l1', 'loss_mse', 'loss_tile', 'psnr'], 1, 0.0005)
"""

from __future__ import annotations

import math
from typing import Callable, Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

__all__ = ["Updater", "WorldModelUpdater", "TokenizerUpdater", "warmup_cosine", "ramped_cosine",
           "decay_param_groups", "NO_DECAY_MODULES"]

NO_DECAY_MODULES = ("action_emb",)
"""Submodule names that embed although they are ``nn.Linear`` (continuous actions)."""

GradientAverage = Callable[[list[nn.Parameter]], None]
"""Averages the parameters' gradients across processes in place (data-parallel training)."""


def warmup_cosine(step: int, total: int, peak: float, warmup: int) -> float:
    """The main job's learning rate at ``step`` of ``total``: linear warm-up to ``peak`` over
    ``warmup`` steps, then a cosine decay to a tenth of ``peak`` at ``total``.

    Examples:
        >>> [round(warmup_cosine(s, total=12, peak=1.0, warmup=2), 4) for s in (0, 1, 2, 7, 12)]
        [0.5, 1.0, 1.0, 0.55, 0.1]
    """
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def ramped_cosine(step: int, total: int, peak: float, warmup: int) -> float:
    """Decoder refinement's learning rate at ``step`` of ``total``: a cosine from ``peak`` to
    zero over the ``total`` steps, times a linear ramp over the first ``warmup``.

    Examples:
        >>> [round(ramped_cosine(s, total=4, peak=1.0, warmup=2), 4) for s in (0, 1, 2, 3)]
        [0.5, 0.8536, 0.5, 0.1464]
    """
    scale = min(1.0, (step + 1) / max(warmup, 1)) * 0.5 * (1 + math.cos(math.pi * step / total))
    return peak * scale


def decay_param_groups(module: nn.Module, weight_decay: float) -> list[dict]:
    """``[{"params": decayed, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0}]``
    for ``torch.optim.AdamW``: decayed are the ``weight`` of every ``nn.Linear`` submodule
    not in :data:`NO_DECAY_MODULES`; every other parameter is in the second group.

    Examples:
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


class Updater:
    """One optimisation step of a loss module per :meth:`update`.

    Args:
        loss: a module whose output's ``loss_*`` entries sum to the training loss; its
            ``set_step(step)`` is called before each forward pass where it has one.
        optimizer: what steps the parameters.
        params: the parameters whose gradients are averaged and clipped, in this order (the
            clip's norm sums over them in it); default: the optimiser's.
        schedule: ``step -> learning rate``, set on every parameter group before each step
            (``None``: the optimiser's rate stays).
        clip_norm: clip the gradients' global norm to this (``None``: no clip).
        average_gradients: called on ``params`` after backward (data-parallel training).

    ``step`` counts the updates done; it is the step the schedule and ``set_step`` see next
    (a resumed run sets it to where it stopped).
    """

    def __init__(self, loss: nn.Module, optimizer: torch.optim.Optimizer, params: Iterable[nn.Parameter] | None = None,
                 *, schedule: Callable[[int], float] | None = None, clip_norm: float | None = None,
                 average_gradients: GradientAverage | None = None):
        if clip_norm is not None and not clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0 or None, got {clip_norm}")
        self.loss = loss
        self.optimizer = optimizer
        self.params = list(params) if params is not None else [p for g in optimizer.param_groups for p in g["params"]]
        if not self.params:
            raise ValueError("the updater has no parameters to train")
        self.schedule = schedule
        self.clip_norm = clip_norm
        self.average_gradients = average_gradients
        self.step = 0

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One step on ``batch``; returns the loss's output, detached, with ``grad_norm``
        (the norm before clipping) where the updater clips."""
        if self.schedule is not None:
            lr = self.schedule(self.step)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        set_step = getattr(self.loss, "set_step", None)
        if set_step is not None:
            set_step(self.step)  # the loss ramps its counterfactual terms (cf_warmup)
        out = self.loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.average_gradients is not None:
            self.average_gradients(self.params)
        grad_norm = None
        if self.clip_norm is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.clip_norm)
        self.optimizer.step()
        self.step += 1
        out = out.detach()
        if grad_norm is not None:
            out.set("grad_norm", grad_norm.detach())
        return out


class WorldModelUpdater(Updater):
    """The transformer's step: AdamW (``betas=(0.9, 0.95)``) with weight decay on the linear
    maps only (:func:`decay_param_groups`), the gradients of ``model.transformer`` clipped
    to a global norm of ``clip_norm``. ``loss`` is a world-model objective
    (:func:`~coco_rl.objectives.make_loss`).

    Examples:
        >>> import torch
        >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
        >>> from coco_rl.objectives import LossConfig, make_loss
        >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1))
        >>> loss = make_loss(LossConfig(kind="baseline"), model, 1)
        >>> updater = WorldModelUpdater(model, loss, lr=1e-3, weight_decay=0.01)
        >>> [g["weight_decay"] for g in updater.optimizer.param_groups], updater.clip_norm
        ([0.01, 0.0], 1.0)
    """

    def __init__(self, model: nn.Module, loss: nn.Module, *, lr: float, weight_decay: float,
                 schedule: Callable[[int], float] | None = None, clip_norm: float | None = 1.0,
                 average_gradients: GradientAverage | None = None):
        optimizer = torch.optim.AdamW(decay_param_groups(model.transformer, weight_decay), lr=lr, betas=(0.9, 0.95))
        super().__init__(loss, optimizer, model.transformer.parameters(), schedule=schedule, clip_norm=clip_norm,
                         average_gradients=average_gradients)


class TokenizerUpdater(Updater):
    """The tokenizer's step: AdamW without weight decay on ``params`` (default: all of
    ``loss.tokenizer``'s; decoder refinement passes the decoder's), no clip. ``loss`` is a
    :class:`~coco_rl.objectives.TokenizerLoss`."""

    def __init__(self, loss: nn.Module, params: Iterable[nn.Parameter] | None = None, *, lr: float,
                 schedule: Callable[[int], float] | None = None, average_gradients: GradientAverage | None = None):
        params = list(params) if params is not None else list(loss.tokenizer.parameters())
        optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
        super().__init__(loss, optimizer, params, schedule=schedule, average_gradients=average_gradients)

    def update_frames(self, frames: torch.Tensor, batch: int, generator: torch.Generator | None = None) -> TensorDictBase:
        """One step on ``batch`` frames drawn uniformly, with replacement, from ``frames``
        ``[N, 3, H, W]`` with ``generator`` (the global one when ``None``)."""
        idx = torch.randint(0, len(frames), (batch,), generator=generator)
        pixels = frames[idx].to(self.params[0].device)
        return self.update(TensorDict({self.loss.tensor_keys.pixels: pixels}, batch_size=[batch]))

"""Counterfactual interventions as TorchRL transforms: ``ZeroAction``, ``InverseAction``,
``MirrorAction``.

On an env they use TorchRL's inverse-transform path (``in_keys_inv``): the policy's
action is what the rollout records, the intervened action is what the wrapped env
receives. Called directly on a TensorDict (a replay-buffer batch, or appended to a
replay buffer) they rewrite the action entries in the batch, and ``MirrorAction`` also
flips the pixel entries (root and ``"next"``).

All three read the maps from one :mod:`coco_rl.actions` algebra, so an env, a loss and
a metric agree on what "inverse" and "mirror" mean.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.envs import Compose, TransformedEnv
    >>> from torchrl.envs.utils import check_env_specs
    >>> from coco_rl.actions import MINIGRID
    >>> from coco_rl.envs import MiniGridPixelEnv
    >>> from coco_rl.transforms import InverseAction, MirrorAction, ZeroAction
    >>> env = TransformedEnv(MiniGridPixelEnv(), Compose(MirrorAction(MINIGRID), InverseAction(MINIGRID)))
    >>> check_env_specs(env, seed=0)
    >>> batch = TensorDict(action=torch.nn.functional.one_hot(torch.tensor([0, 2]), 4), batch_size=[2])
    >>> InverseAction(MINIGRID)(batch.clone())["inverse_valid"].tolist()
    [True, False]
    >>> ZeroAction(MINIGRID)(batch.clone())["action"].argmax(-1).tolist()
    [3, 3]
"""

from __future__ import annotations

from typing import Literal, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from .actions import ActionAlgebra

__all__ = ["ZeroAction", "InverseAction", "MirrorAction", "flip_width"]


def flip_width(pixels: torch.Tensor) -> torch.Tensor:
    """Horizontal flip of ``[..., C, H, W]`` frames (the image x axis is the last dim)."""
    return pixels.flip(-1)


class _ActionIntervention(Transform):
    """Shared plumbing: key handling, input checks, env path vs batch path."""

    invertible = True

    def __init__(
        self,
        algebra: ActionAlgebra,
        action_key: NestedKey = "action",
        form: Literal["onehot", "index"] = "onehot",
    ):
        super().__init__(
            in_keys=[action_key],
            out_keys=[action_key],
            in_keys_inv=[action_key],
            out_keys_inv=[action_key],
        )
        if form not in ("onehot", "index"):
            raise ValueError(f"form must be 'onehot' or 'index', got {form!r}")
        self.algebra = algebra
        self.action_key = action_key
        self.form = form

    # --------------------------------------------------------------- checks
    def _check(self, action: torch.Tensor) -> None:
        try:
            self.algebra.validate(action, self.form)
        except ValueError as err:
            raise ValueError(f"{type(self).__name__} on {self.action_key!r}: {err}") from None
        parent = self.parent
        if parent is not None:
            spec = parent.full_action_spec.get(self.action_key, None)
            if spec is not None and not spec.is_in(action):
                raise ValueError(
                    f"{type(self).__name__}: action {action.tolist()} under {self.action_key!r} "
                    f"is outside the action spec {spec}"
                )

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"{type(self).__name__}: key {key!r} not found; the tensordict holds "
                f"{sorted(map(str, tensordict.keys(True, True)))}"
            )
        return value

    # the intervention itself: subclasses implement this on a validated action
    def _intervene(self, action: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    # ------------------------------------------------------------ env path
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._get(tensordict, self.action_key)
        self._check(action)
        tensordict.set(self.action_key, self._intervene(action, tensordict))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # observations are left alone (MirrorAction overrides)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    # ---------------------------------------------------------- batch path
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._get(tensordict, self.action_key)
        self._check(action)
        tensordict.set(self.action_key, self._intervene(action, tensordict))
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(action_key={self.action_key!r}, algebra={type(self.algebra).__name__})"


class ZeroAction(_ActionIntervention):
    """Replace the action with the algebra's zero action (MiniGrid: noop; continuous: zeros
    on the controlled dims).

    Args:
        algebra: the action algebra (e.g. :data:`coco_rl.actions.MINIGRID`).
        action_key: the action entry.
        form: ``"onehot"`` (default, the data contract) or ``"index"`` for categorical actions.
    """

    def _intervene(self, action, tensordict):
        return self.algebra.zero_action(action, self.form)


class InverseAction(_ActionIntervention):
    """Replace each action with its inverse (MiniGrid: left <-> right).

    An action without an inverse (MiniGrid's forward) is handled by ``on_invalid``:
    ``"zero"`` sends the zero action, ``"keep"`` sends the action unchanged, ``"raise"``
    raises. On a batch the validity mask is written to ``valid_key``; on an env it is
    recorded as ``("next", valid_key)`` in the rollout, so a substituted step is never
    silent.

    This transform maps single steps. For the inverse of a whole sequence (reversed order)
    on a ``[B, T]`` batch, use ``reverse_time=True`` on the batch path.

    Args:
        algebra: the action algebra.
        action_key: the action entry.
        on_invalid: ``"zero"`` (default), ``"keep"`` or ``"raise"``.
        valid_key: where the validity mask goes (``None``: not written).
        reverse_time: on the batch path, also reverse the order along ``time_dim``.
        time_dim: the batch dim holding time when ``reverse_time``.
        form: ``"onehot"`` or ``"index"``.
    """

    def __init__(
        self,
        algebra: ActionAlgebra,
        action_key: NestedKey = "action",
        *,
        on_invalid: Literal["zero", "keep", "raise"] = "zero",
        valid_key: NestedKey | None = "inverse_valid",
        reverse_time: bool = False,
        time_dim: int = -1,
        form: Literal["onehot", "index"] = "onehot",
    ):
        super().__init__(algebra, action_key, form)
        if on_invalid not in ("zero", "keep", "raise"):
            raise ValueError(f"on_invalid must be 'zero', 'keep' or 'raise', got {on_invalid!r}")
        self.on_invalid = on_invalid
        self.valid_key = valid_key
        self.reverse_time = reverse_time
        self.time_dim = time_dim

    def _map(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inv, valid = self.algebra.inverse_action(action, self.form)
        if not valid.all():
            if self.on_invalid == "raise":
                raise ValueError(
                    f"InverseAction: some actions have no inverse (validity {valid.tolist()}); "
                    "use on_invalid='zero' or 'keep' to allow them"
                )
            if self.on_invalid == "keep":
                mask = valid if self.form == "index" else valid.unsqueeze(-1)
                inv = torch.where(mask, inv, action)
        return inv, valid

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._get(tensordict, self.action_key)
        self._check(action)
        inv, valid = self._map(action)
        tensordict.set(self.action_key, inv)
        if self.valid_key is not None:
            # TransformedEnv merges what the inverse pass writes under "next" into the step output
            tensordict.set(("next", self.valid_key), valid.unsqueeze(-1))
        return tensordict

    def _reset(self, tensordict, tensordict_reset):
        if self.valid_key is not None:
            shape = tensordict_reset.batch_size + (1,)
            tensordict_reset.set(self.valid_key, torch.ones(shape, dtype=torch.bool, device=tensordict_reset.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.valid_key is not None:
            observation_spec[self.valid_key] = Categorical(
                2,
                observation_spec.shape + (1,),
                dtype=torch.bool,
                device=observation_spec.device,
            )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._get(tensordict, self.action_key)
        self._check(action)
        inv, valid = self._map(action)
        if self.reverse_time:
            tdim = self.time_dim % tensordict.batch_dims
            inv, valid = inv.flip(tdim), valid.flip(tdim)
        tensordict.set(self.action_key, inv)
        if self.valid_key is not None:
            tensordict.set(self.valid_key, valid)
        return tensordict


class MirrorAction(_ActionIntervention):
    """The mirrored world: flip pixel observations along the width and mirror the action
    (MiniGrid: left <-> right).

    On an env, the observations the policy sees are flipped (at reset too) and the
    policy's action is mirrored back before it reaches the env, so the policy acts in a
    consistent mirrored world. On a batch, the action and the pixel entries at the root and
    under ``"next"`` are mirrored.

    Args:
        algebra: the action algebra.
        action_key: the action entry.
        pixel_keys: observation entries to flip (``[..., C, H, W]``); ``()`` for envs
            without pixels.
        form: ``"onehot"`` or ``"index"``.
    """

    def __init__(
        self,
        algebra: ActionAlgebra,
        action_key: NestedKey = "action",
        pixel_keys: Sequence[NestedKey] = ("pixels",),
        form: Literal["onehot", "index"] = "onehot",
    ):
        super().__init__(algebra, action_key, form)
        self.pixel_keys = list(pixel_keys)

    def _intervene(self, action, tensordict):
        return self.algebra.mirror_action(action, self.form)

    def _flip(self, tensordict: TensorDictBase, keys) -> TensorDictBase:
        for key in keys:
            pix = self._get(tensordict, key)
            if pix.ndim < 3:
                raise ValueError(f"MirrorAction: {key!r} must be [..., C, H, W], got shape {tuple(pix.shape)}")
            tensordict.set(key, flip_width(pix))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._flip(next_tensordict, self.pixel_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = super().forward(tensordict)
        keys = list(self.pixel_keys)
        for key in self.pixel_keys:
            next_key = ("next", *unravel_key(key)) if isinstance(unravel_key(key), tuple) else ("next", key)
            if tensordict.get(next_key, None) is not None:
                keys.append(next_key)
        return self._flip(tensordict, keys)

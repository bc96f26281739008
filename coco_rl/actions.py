"""The action algebra: zero, inverse and mirror maps on action tensors.

One set of pure tensor functions serves the intervention transforms, the CoCo losses
and the metrics, so that "the inverse of this action" means the same thing everywhere.

Two families:

* :class:`DiscreteActionAlgebra`: a table over ``n`` named actions. Actions come either
  one-hot (``[..., n]``, the data contract) or as categorical indices (``[...]``).
  ``inverse[i] == -1`` marks an action without an inverse; every inverse call returns a
  validity mask next to the mapped action so that such actions are never silently given
  a wrong target.
* :class:`ContinuousActionAlgebra`: per-dimension rules on ``[..., A]`` vectors: which
  dims the inverse negates, which the mirror negates, which the zero action sets to
  zero. Dims outside those sets (a gripper, say) are left alone.

The inverse of a *sequence* ``a_1..a_K`` is the reversed sequence of per-step inverses
``I(a_K)..I(a_1)`` (undo the last step first).

Examples:
    >>> import torch
    >>> from coco_rl.actions import MINIGRID, inverse_sequence, mirror_action
    >>> a = torch.nn.functional.one_hot(torch.tensor([0, 2, 1]), 4)  # left, forward, right
    >>> inv, valid = inverse_sequence(a, MINIGRID, time_dim=0)
    >>> inv.argmax(-1).tolist(), valid.tolist()  # reversed; forward has none (-> noop, masked)
    ([0, 3, 1], [True, False, True])
    >>> mirror_action(a, MINIGRID).argmax(-1).tolist()
    [1, 2, 0]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Union

import torch

__all__ = [
    "DiscreteActionAlgebra",
    "ContinuousActionAlgebra",
    "ActionAlgebra",
    "zero_action",
    "inverse_action",
    "inverse_sequence",
    "mirror_action",
    "MINIGRID",
    "BAIR",
    "ROBONET",
    "METAWORLD",
    "PRESETS",
    "get_algebra",
]

Form = Literal["onehot", "index"]


@dataclass(frozen=True)
class DiscreteActionAlgebra:
    """Zero / inverse / mirror tables over ``n`` discrete actions."""

    names: tuple[str, ...]
    """Action names, in index order."""
    zero: int
    """Index of the action that leaves the scene unchanged (a no-op)."""
    inverse: tuple[int, ...]
    """``inverse[i]``: index of the action undoing ``i``, or -1 when none exists."""
    mirror: tuple[int, ...]
    """``mirror[i]``: the action that plays ``i``'s role in the horizontally mirrored scene."""
    evaluated: tuple[int, ...] = ()
    """Actions scored by branch-form ARC (empty: all but ``zero``)."""
    kind: str = field(default="discrete", init=False)

    def __post_init__(self):
        n = len(self.names)
        if len(self.inverse) != n or len(self.mirror) != n:
            raise ValueError(
                f"inverse ({len(self.inverse)}) and mirror ({len(self.mirror)}) tables must "
                f"have one entry per action ({n})"
            )
        if not 0 <= self.zero < n:
            raise ValueError(f"zero={self.zero} is not an action index in [0, {n})")
        for i, j in enumerate(self.inverse):
            if j != -1 and not 0 <= j < n:
                raise ValueError(f"inverse[{i}]={j} is neither -1 nor an action index")
        if sorted(self.mirror) != list(range(n)):
            raise ValueError(f"mirror={self.mirror} must be a permutation of range({n})")
        for i in range(n):
            if self.mirror[self.mirror[i]] != i:
                raise ValueError(f"mirror must be an involution; mirror[mirror[{i}]] != {i}")
        if not self.evaluated:
            object.__setattr__(self, "evaluated", tuple(i for i in range(n) if i != self.zero))

    @property
    def n(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown action {name!r}; actions are {self.names}") from None

    # ------------------------------------------------------------------ forms
    def validate(self, action: torch.Tensor, form: Form = "onehot") -> None:
        """Raise ``ValueError`` unless ``action`` is a well-formed action of this algebra."""
        if form == "onehot":
            if action.ndim == 0 or action.shape[-1] != self.n:
                raise ValueError(
                    f"one-hot actions must have last dim {self.n} ({self.names}), got shape "
                    f"{tuple(action.shape)}"
                )
            a = action.to(torch.float32)
            if not (((a == 0) | (a == 1)).all() and (a.sum(-1) == 1).all()):
                raise ValueError(
                    f"action is not one-hot over {self.n} actions: values "
                    f"{action.reshape(-1, self.n)[:4].tolist()}..."
                )
        elif form == "index":
            if action.is_floating_point() or action.dtype == torch.bool:
                raise ValueError(f"index actions must be integers, got dtype {action.dtype}")
            if action.numel() and (action.min() < 0 or action.max() >= self.n):
                raise ValueError(
                    f"action index out of range [0, {self.n}): min {int(action.min())}, "
                    f"max {int(action.max())}"
                )
        else:
            raise ValueError(f"form must be 'onehot' or 'index', got {form!r}")

    def _to_index(self, action: torch.Tensor, form: Form) -> torch.Tensor:
        if form == "index":
            return action
        # bool one-hots (TorchRL's OneHot default) have no argmax
        return (action.to(torch.uint8) if action.dtype == torch.bool else action).argmax(-1)

    def _from_index(self, idx: torch.Tensor, like: torch.Tensor, form: Form) -> torch.Tensor:
        if form == "index":
            return idx.to(like.dtype)
        return torch.nn.functional.one_hot(idx, self.n).to(like.dtype)

    def _table(self, values, device) -> torch.Tensor:
        return torch.tensor(values, dtype=torch.long, device=device)

    # ------------------------------------------------------------------- maps
    def zero_action(self, action: torch.Tensor, form: Form = "onehot") -> torch.Tensor:
        """The no-op, shaped and typed like ``action``."""
        idx = torch.full_like(self._to_index(action, form), self.zero, dtype=torch.long)
        return self._from_index(idx, action, form)

    def inverse_action(
        self, action: torch.Tensor, form: Form = "onehot"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step inverse and its validity mask ``[...]`` (False: no inverse exists).

        Where no inverse exists the returned action is the zero action, so the tensor is
        always a valid action; callers must use the mask.
        """
        idx = self._to_index(action, form).long()
        inv = self._table(self.inverse, idx.device)[idx]
        valid = inv >= 0
        inv = torch.where(valid, inv, torch.full_like(inv, self.zero))
        return self._from_index(inv, action, form), valid

    def mirror_action(self, action: torch.Tensor, form: Form = "onehot") -> torch.Tensor:
        idx = self._to_index(action, form).long()
        return self._from_index(self._table(self.mirror, idx.device)[idx], action, form)

    def time_dim(self, action: torch.Tensor, form: Form) -> int:
        return -2 if form == "onehot" else -1


@dataclass(frozen=True)
class ContinuousActionAlgebra:
    """Per-dimension zero / inverse / mirror rules for ``[..., dim]`` action vectors."""

    dim: int
    """Action dimensionality ``A``."""
    inverse_negate: tuple[int, ...]
    """Dims the inverse negates (displacements); the others are kept (e.g. a gripper)."""
    mirror_negate: tuple[int, ...]
    """Dims aligned with the image x axis, negated by the horizontal mirror."""
    zero_dims: tuple[int, ...]
    """Dims the zero action sets to 0 (the controlled displacements); others are kept."""
    mirror_swap: tuple[tuple[int, int], ...] = ()
    """Pairs of dims the mirror exchanges (before negating ``mirror_negate``): for a camera
    whose image x axis is diagonal to the world axes, the reflection swaps them."""
    dim_names: tuple[str, ...] = ()
    """Optional names of the dims, for documentation and error messages."""
    low: float | None = None
    """Lower bound of every dim, checked by :meth:`validate` and used as the env's action
    spec; ``low`` and ``high`` are given together or not at all (then unbounded)."""
    high: float | None = None
    """Upper bound of every dim (see ``low``)."""
    kind: str = field(default="continuous", init=False)

    def __post_init__(self):
        for name in ("inverse_negate", "mirror_negate", "zero_dims"):
            for d in getattr(self, name):
                if not 0 <= d < self.dim:
                    raise ValueError(f"{name} holds dim {d}, outside [0, {self.dim})")
        swapped = [d for pair in self.mirror_swap for d in pair]
        if any(len(pair) != 2 for pair in self.mirror_swap) or len(set(swapped)) != len(swapped):
            raise ValueError(f"mirror_swap must hold disjoint pairs of dims, got {self.mirror_swap}")
        for d in swapped:
            if not 0 <= d < self.dim:
                raise ValueError(f"mirror_swap holds dim {d}, outside [0, {self.dim})")
        for a, b in self.mirror_swap:
            if (a in self.mirror_negate) != (b in self.mirror_negate):
                # otherwise mirroring twice would not give the action back
                raise ValueError(f"mirror_swap pair {(a, b)} must be negated together or not at all")
        if self.dim_names and len(self.dim_names) != self.dim:
            raise ValueError(f"dim_names has {len(self.dim_names)} names for {self.dim} dims")
        if (self.low is None) != (self.high is None):
            # one-sided bounds have no Bounded spec, so the env and the check would disagree
            raise ValueError(f"give both low and high or neither, got low={self.low}, high={self.high}")
        if self.low is not None and not float(self.low) < float(self.high):
            raise ValueError(f"low must be below high, got low={self.low}, high={self.high}")

    @property
    def n(self) -> int:
        return self.dim

    def _sign(self, dims, like: torch.Tensor) -> torch.Tensor:
        s = torch.ones(self.dim, dtype=like.dtype, device=like.device)
        s[list(dims)] = -1
        return s

    def validate(self, action: torch.Tensor, form: Form = "onehot") -> None:
        if action.ndim == 0 or action.shape[-1] != self.dim:
            raise ValueError(
                f"continuous actions must have last dim {self.dim}, got shape {tuple(action.shape)}"
            )
        if not action.is_floating_point():
            raise ValueError(f"continuous actions must be floating point, got {action.dtype}")
        if not torch.isfinite(action).all():
            raise ValueError("action holds NaN or inf values")
        if self.low is not None:
            outside = (action < self.low) | (action > self.high)
            if outside.any():
                where = outside.nonzero()[0].tolist()
                value = float(action[tuple(where)])
                side = "below the lower" if value < self.low else "above the upper"
                dim = f" ({self.dim_names[where[-1]]})" if self.dim_names else ""
                raise ValueError(
                    f"action value {value:g} at index {where}{dim} is {side} bound: every dim must "
                    f"lie in [{self.low:g}, {self.high:g}] ({int(outside.sum())} value(s) outside)"
                )

    def zero_action(self, action: torch.Tensor, form: Form = "onehot") -> torch.Tensor:
        keep = torch.ones(self.dim, dtype=action.dtype, device=action.device)
        keep[list(self.zero_dims)] = 0
        return action * keep

    def inverse_action(
        self, action: torch.Tensor, form: Form = "onehot"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        valid = torch.ones(action.shape[:-1], dtype=torch.bool, device=action.device)
        return action * self._sign(self.inverse_negate, action), valid

    def mirror_action(self, action: torch.Tensor, form: Form = "onehot") -> torch.Tensor:
        if self.mirror_swap:
            perm = list(range(self.dim))
            for a, b in self.mirror_swap:
                perm[a], perm[b] = b, a
            action = action[..., perm]
        return action * self._sign(self.mirror_negate, action)

    def time_dim(self, action: torch.Tensor, form: Form) -> int:
        return -2


ActionAlgebra = Union[DiscreteActionAlgebra, ContinuousActionAlgebra]

def zero_action(action: torch.Tensor, algebra: ActionAlgebra, form: Form = "onehot") -> torch.Tensor:
    """The zero action shaped like ``action``."""
    return algebra.zero_action(action, form)


def inverse_action(
    action: torch.Tensor, algebra: ActionAlgebra, form: Form = "onehot"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step inverse ``I(a)`` and its validity mask (shape ``action`` minus the action dim)."""
    return algebra.inverse_action(action, form)


def inverse_sequence(
    actions: torch.Tensor, algebra: ActionAlgebra, time_dim: int | None = None, form: Form = "onehot"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of a sequence: the reversed sequence of per-step inverses.

    Args:
        actions: ``[..., K, n]`` (one-hot / continuous) or ``[..., K]`` (index form).
        time_dim: the dim holding ``K``; defaults to the one before the action dim
            (the last dim in index form).

    Returns:
        ``(inverse, valid)`` where ``valid[..., k]`` says whether step ``k`` of the
        returned sequence has an inverse. ``valid.all(-1)`` marks fully invertible sequences.
    """
    if time_dim is None:
        time_dim = algebra.time_dim(actions, form)
    inv, valid = algebra.inverse_action(actions, form)
    tdim_valid = time_dim
    if (form == "onehot" or algebra.kind == "continuous") and time_dim < 0:
        # the mask lacks the action dim, so a dim counted from the end moves by one
        tdim_valid = time_dim + 1
    return inv.flip(time_dim), valid.flip(tdim_valid)


def mirror_action(action: torch.Tensor, algebra: ActionAlgebra, form: Form = "onehot") -> torch.Tensor:
    """The action that plays ``action``'s role in the horizontally mirrored scene."""
    return algebra.mirror_action(action, form)


# --------------------------------------------------------------------- presets
MINIGRID = DiscreteActionAlgebra(
    names=("left", "right", "forward", "noop"),
    zero=3,
    inverse=(1, 0, -1, 3),
    mirror=(1, 0, 2, 3),
    evaluated=(0, 1, 2),
)
"""MiniGrid navigation: turning left and right undo each other, ``forward`` has no
inverse (there is no backward move), ``noop`` is its own inverse and the zero action.
Mirroring the scene swaps left and right and keeps forward and noop."""

BAIR = ContinuousActionAlgebra(
    dim=4,
    inverse_negate=(0, 1),
    mirror_negate=(1,),
    zero_dims=(0, 1),
    dim_names=("dx", "dy", "lift", "gripper"),
    low=-1.0,
    high=1.0,
)
"""BAIR robot pushing (4-D, bounded to [-1, 1]): planar end-effector displacement ``dx, dy``
plus two discrete-valued commands (lift, gripper) that are left alone. Inverse negates the
planar displacement; the zero action zeroes it. The dataset documents no action range; the
bounds are this project's choice, wide for per-step displacements and the two commands,
and converted files are not rescaled, so an out-of-range action raises (re-scale such data,
or define an algebra with other bounds). The fixed camera looks along the
robot's x axis, so the image x axis follows ``dy`` and the mirror negates ``dy``. This
camera alignment is this project's assumption; check it on your data (delta-form ARC
of the mirrored batch) before relying on ASC2 there."""

ROBONET = ContinuousActionAlgebra(
    dim=5,
    inverse_negate=(0, 1, 2, 3),
    mirror_negate=(1, 3),
    zero_dims=(0, 1, 2, 3),
    dim_names=("dx", "dy", "dz", "dyaw", "gripper"),
    low=-1.0,
    high=1.0,
)
"""RoboNet (5-D after padding/truncation, bounded to [-1, 1]): end-effector ``dx, dy, dz``,
wrist rotation ``dyaw`` and a gripper command. The files carry per-robot bounds
(``env/low_bound``, ``env/high_bound``) that differ between robots; [-1, 1] is this
project's single documented range for the mixed dataset (per-step displacements and
rotations, and the gripper command), checked as for BAIR. Inverse negates the four displacement dims and keeps the
gripper; a mirror about the camera's vertical plane negates the lateral ``dy`` and the
rotation ``dyaw``. RoboNet mixes robots and cameras, so the mirror is a dataset-level
approximation (the paper treats ASC2 as an approximate regularizer)."""

METAWORLD = ContinuousActionAlgebra(
    dim=4,
    inverse_negate=(0, 1, 2),
    mirror_negate=(),
    zero_dims=(0, 1, 2),
    mirror_swap=((0, 1),),
    dim_names=("dx", "dy", "dz", "gripper"),
    low=-1.0,
    high=1.0,
)
"""MetaWorld (4-D in [-1, 1]), ``corner`` camera: hand displacement ``dx, dy, dz`` and
gripper effort. Inverse negates the displacement and keeps the gripper; zero stops the
hand. The corner camera's image x axis is the world direction ``(-1, 1, 0) / sqrt(2)``
(its ``xyaxes`` in MetaWorld's ``xyz_base.xml``), so the horizontal image mirror is the
reflection in the vertical plane normal to it, which exchanges ``dx`` and ``dy`` and keeps
``dz`` and the gripper. (The mirrored scene is not a MetaWorld scene; ASC2 uses it as an
approximate equivariance, as for BAIR.)"""

PRESETS: dict[str, ActionAlgebra] = {
    "minigrid": MINIGRID,
    "bair": BAIR,
    "robonet": ROBONET,
    "metaworld": METAWORLD,
}


def get_algebra(name: str) -> ActionAlgebra:
    """Look up a preset by name (``minigrid``, ``bair``, ``robonet``, ``metaworld``)."""
    try:
        return PRESETS[name.lower()]
    except KeyError:
        raise KeyError(f"unknown action algebra {name!r}; presets are {sorted(PRESETS)}") from None

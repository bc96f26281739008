"""Behaviour policies for Mini-SSMB: where the dataset's statistical bias comes from.

The default, :class:`StateRulePolicy`, makes the factual action largely predictable
from the frame itself: forward when the cell ahead is free, a turn otherwise, with a
small share ``epsilon`` of random actions, and never the no-op. A world model trained
on that stream can fit it by reading the scene and ignoring the action, and it never
sees the zero action at all: the shortcut CoCo is about.

Every policy returns the algebra action index (0 left, 1 right, 2 forward, 3 noop) and
whether its rule (rather than chance) decided it.

Examples:
    >>> import numpy as np
    >>> from coco_rl.data.policies import make_policy
    >>> from coco_rl.envs.minigrid import CoCoMiniGridEnv
    >>> env = CoCoMiniGridEnv(); _ = env.reset(seed=0)
    >>> policy = make_policy("state", epsilon=0.0)
    >>> action, by_rule = policy(env.get_state(), np.random.default_rng(0))
    >>> by_rule, action in (0, 1, 2)
    (True, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..envs.minigrid import MiniGridState, forward_blocked

__all__ = ["StateRulePolicy", "UniformPolicy", "FixedProbabilityPolicy", "make_policy", "POLICIES"]

LEFT, RIGHT, FORWARD, NOOP = 0, 1, 2, 3


@dataclass(frozen=True)
class StateRulePolicy:
    """Forward if the cell ahead is free, else turn left or right (50/50); ``epsilon``
    of the steps are uniform over left/right/forward. Never noop."""

    epsilon: float = 0.1
    """Probability of a uniformly random (non-noop) action."""

    def __call__(self, state: MiniGridState, rng: np.random.Generator) -> tuple[int, bool]:
        if rng.random() < self.epsilon:
            return int(rng.integers(0, 3)), False
        if not forward_blocked(state):
            return FORWARD, True
        # both turns equally likely keeps the policy mirror-symmetric
        return (LEFT if rng.random() < 0.5 else RIGHT), True


@dataclass(frozen=True)
class UniformPolicy:
    """Uniform over all four actions, noop included: the unbiased control."""

    def __call__(self, state: MiniGridState, rng: np.random.Generator) -> tuple[int, bool]:
        return int(rng.integers(0, 4)), False


@dataclass(frozen=True)
class FixedProbabilityPolicy:
    """State-independent action probabilities ``(left, right, forward, noop)``."""

    probs: tuple[float, float, float, float] = (0.25, 0.25, 0.4, 0.1)

    def __post_init__(self):
        p = np.asarray(self.probs, dtype=np.float64)
        if p.shape != (4,) or (p < 0).any() or not np.isclose(p.sum(), 1.0):
            raise ValueError(f"probs must be 4 non-negative numbers summing to 1, got {self.probs}")

    def __call__(self, state: MiniGridState, rng: np.random.Generator) -> tuple[int, bool]:
        return int(rng.choice(4, p=np.asarray(self.probs))), False


POLICIES = {"state": StateRulePolicy, "uniform": UniformPolicy, "fixed": FixedProbabilityPolicy}


def make_policy(name: str, **kwargs):
    """Build a behaviour policy by name: ``state`` (default bias), ``uniform``, ``fixed``."""
    try:
        cls = POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown behaviour policy {name!r}; choose from {sorted(POLICIES)}") from None
    return cls(**kwargs)

"""The objectives' options: :class:`LossConfig`, whose defaults are the paper's and stated here only.

A recipe's preset overrides what it changes (the main job's ``cpu`` preset: no cycle term,
counterfactual branches on a quarter of each batch); :func:`~coco_rl.objectives.make_loss`
builds the loss module of ``kind`` from it.

Examples:
    >>> from coco_rl.objectives import LossConfig
    >>> paper = LossConfig()
    >>> paper.kind, paper.lambda_cyc, paper.cf_fraction, paper.lambda_mir
    ('coco', 1.0, 1.0, 0.1)
    >>> LossConfig(kind="msc2").effective().lambda_mir      # MSC2 has no mirrored branch
    0.0
    >>> LossConfig(cf_fraction=0.0)
    Traceback (most recent call last):
    ...
    ValueError: loss.cf_fraction must be in (0, 1], got 0.0
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["LossConfig", "LOSS_KINDS"]

LOSS_KINDS = ("baseline", "msc2", "asc2", "coco")
"""``baseline``: teacher-forced cross-entropy (``PredictionLoss``); ``msc2``: + cycle and zero
branches; ``asc2``: + the mirrored branch; ``coco``: all of them."""

# the weights each kind leaves out (they are 0 whatever the config says)
_UNUSED = {"baseline": ("lambda_cyc", "lambda_zero", "lambda_mir"), "msc2": ("lambda_mir",),
           "asc2": ("lambda_cyc", "lambda_zero"), "coco": ()}


@dataclass
class LossConfig:
    """The world-model objective and its weights (paper §3.2-3.3; ``coco_rl.objectives.coco``)."""

    kind: str = "coco"
    """``baseline`` | ``msc2`` | ``asc2`` | ``coco`` (:data:`LOSS_KINDS`)."""
    lambda_ref: float = 1.0
    """Weight of the reference branch's teacher-forced cross-entropy."""
    lambda_cyc: float = 1.0
    """Weight of the cycle term (MSC2): the inverse actions, from the greedy rollout's endpoint, back to ``Z_t``."""
    lambda_zero: float = 1.0
    """Weight of the zero-action term (MSC2): the zero action keeps ``Z_t``."""
    lambda_mir: float = 0.1
    """Weight of the mirror-equivariance term (ASC2) on the hidden states."""
    lambda_reward: float = 1.0
    """Weight of the reward head's MSE."""
    lambda_termination: float = 0.1
    """Weight of the termination head's binary cross-entropy."""
    lambda_pix: float = 0.0
    """Weight of the decoded-pixel loss: the softmax's expected FSQ code, decoded, against the decoded target (0: off)."""
    cf_fraction: float = 1.0
    """Share of each batch that also gets the counterfactual branches (zero, inverse, mirror); less is faster."""
    cf_warmup: int = 0
    """Steps over which the counterfactual weights ramp linearly from 0 to their value (0: no ramp)."""
    cycle_context: str = "rollout"
    """Start of the inverse rollout: ``rollout`` (the model's own greedy endpoint, the paper) or ``true`` (the real frames)."""
    cycle_target: str = "start"
    """What the inverse rollout is trained toward: ``start`` (``Z_t`` only, the paper's ``d(S~_t, S_t)``) or ``all`` (every reversed frame)."""

    def __post_init__(self):
        if self.kind not in LOSS_KINDS:
            raise ValueError(f"loss.kind={self.kind!r}: choose {', '.join(LOSS_KINDS[:-1])} or {LOSS_KINDS[-1]}")
        for name in ("lambda_ref", "lambda_cyc", "lambda_zero", "lambda_mir", "lambda_reward", "lambda_termination",
                     "lambda_pix", "cf_warmup"):
            if getattr(self, name) < 0:
                raise ValueError(f"loss.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.cf_fraction <= 1.0:
            raise ValueError(f"loss.cf_fraction must be in (0, 1], got {self.cf_fraction}")
        if self.cycle_context not in ("rollout", "true"):
            raise ValueError(f"loss.cycle_context must be 'rollout' or 'true', got {self.cycle_context!r}")
        if self.cycle_target not in ("start", "all"):
            raise ValueError(f"loss.cycle_target must be 'start' or 'all', got {self.cycle_target!r}")
        if self.kind == "asc2" and self.lambda_mir <= 0:
            raise ValueError(f"loss.kind='asc2' needs loss.lambda_mir > 0, got {self.lambda_mir}")

    def effective(self) -> "LossConfig":
        """This config with the weights its ``kind`` leaves out set to 0 (what the loss module runs)."""
        return dataclasses.replace(self, **{name: 0.0 for name in _UNUSED[self.kind]})

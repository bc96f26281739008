"""Training objectives: the prediction baseline, MSC2, ASC2 and CoCo (TorchRL LossModules),
and the tokenizer loss."""

from .coco import ASC2Loss, CoCoLoss, MSC2Loss, PredictionLoss
from .tokenizer_loss import TokenizerLoss

__all__ = ["ASC2Loss", "CoCoLoss", "MSC2Loss", "PredictionLoss", "TokenizerLoss", "make_loss"]


def make_loss(name: str, world_model, horizon: int = 1, **kwargs):
    """``baseline`` | ``msc2`` | ``asc2`` | ``coco`` -> the loss module."""
    table = {"baseline": PredictionLoss, "msc2": MSC2Loss, "asc2": ASC2Loss, "coco": CoCoLoss}
    try:
        cls = table[name]
    except KeyError:
        raise ValueError(f"unknown loss {name!r}; choose from {sorted(table)}") from None
    return cls(world_model, horizon, **kwargs)

"""Training objectives: the prediction baseline, MSC2, ASC2 and CoCo (TorchRL LossModules),
and the tokenizer loss."""

from .coco import ASC2Loss, CoCoLoss, MSC2Loss, PredictionLoss
from .config import LOSS_KINDS, LossConfig
from .tokenizer_loss import TokenizerLoss

__all__ = ["ASC2Loss", "CoCoLoss", "MSC2Loss", "PredictionLoss", "TokenizerLoss", "LossConfig", "LOSS_KINDS", "make_loss"]


def make_loss(config: LossConfig, world_model, horizon: int = 1):
    """The loss module of ``config.kind`` (``baseline`` | ``msc2`` | ``asc2`` | ``coco``) with ``config``'s weights.

    Examples:
        >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
        >>> loss = make_loss(LossConfig(kind="baseline"), CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)))
        >>> type(loss).__name__, loss.lambda_zero
        ('PredictionLoss', 0.0)
    """
    if not isinstance(config, LossConfig):
        raise TypeError(f"make_loss takes a LossConfig, got {type(config).__name__} (e.g. LossConfig(kind={config!r}))")
    table = {"baseline": PredictionLoss, "msc2": MSC2Loss, "asc2": ASC2Loss, "coco": CoCoLoss}
    return table[config.kind](world_model, horizon, config)

"""The recipes' scalar loggers: TorchRL's ``get_logger``, selected by every recipe's ``logger=`` option.

``csv`` (the default, no dependency) writes ``<out>/<name>/scalars/<tag>.csv``; ``tensorboard``,
``wandb`` and ``mlflow`` need their package (the extras of the same names in pyproject), and a
missing one is an error that names the install command.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from coco_rl.loggers import make_logger
    >>> out = Path(tempfile.mkdtemp())
    >>> log = make_logger("csv", out)
    >>> log.log_scalar("train/loss", 0.5, step=3)
    >>> log_scalars(log, "eval", {"ARC_ref": 0.9, "form": "branch", "n": 3}, step=0)   # numbers only
    ['eval/ARC_ref', 'eval/n']
    >>> sorted(p.name for p in (out / "logs" / "scalars").rglob("*.csv"))
    ['ARC_ref.csv', 'loss.csv', 'n.csv']
    >>> make_logger("paper", out)
    Traceback (most recent call last):
    ...
    ValueError: logger='paper': choose one of csv, tensorboard, wandb, mlflow
"""

from __future__ import annotations

import importlib.util
import os

from torchrl.record.loggers import Logger, get_logger

__all__ = ["LOGGERS", "check_logger", "make_logger", "log_scalars"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
"""The ``logger=`` values: TorchRL's loggers (``csv`` needs no package)."""

_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def check_logger(kind: str) -> str:
    """``kind`` if it is one of :data:`LOGGERS`, else a ``ValueError`` naming it (a config's check)."""
    if kind not in LOGGERS:
        raise ValueError(f"logger={kind!r}: choose one of {', '.join(LOGGERS)}")
    return kind


def make_logger(kind: str, out: str | os.PathLike, name: str = "logs") -> Logger:
    """The ``kind`` logger of a run writing under ``out`` (its experiment ``name``)."""
    check_logger(kind)
    package = _PACKAGES.get(kind)
    if package and importlib.util.find_spec(package) is None:
        raise ImportError(f"logger={kind} needs the {package!r} package: pip install 'coco_rl[{kind}]' "
                          f"(or logger=csv, which needs none)")
    return get_logger(kind, logger_name=str(out), experiment_name=name)


def log_scalars(logger: Logger, prefix: str, values: dict, step: int = 0) -> list[str]:
    """Log every number of ``values`` (not bools) as ``<prefix>/<key>`` at ``step``; returns the tags."""
    tags = []
    for key, value in values.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            logger.log_scalar(f"{prefix}/{key}", float(value), step=step)
            tags.append(f"{prefix}/{key}")
    return tags

"""World-model checkpoints: safetensors weights + a JSON config, never pickled.

A checkpoint is a folder::

    ckpt/
      model.safetensors   the state dict (tensors only)
      config.json         {"format", "format_version", "model": WorldModelConfig, "training": {...},
                           "weights_sha256": ...}

It is written under a temporary name and renamed when complete. Loading checks the
JSON, the SHA-256 of the weights, that the config builds a model and that every tensor
name and shape matches it; any failure names the file and the problem.

Examples:
    >>> import tempfile, torch
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig, load_checkpoint, save_checkpoint
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny"))
    >>> path = save_checkpoint(model, tempfile.mkdtemp() + "/ckpt", training={"steps": 0})
    >>> again = load_checkpoint(path)
    >>> all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))
    True
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..cli import flatten
from ..io import atomic_directory, check_state_dict, differing_options, read_json, sha256_file, write_json
from .world_model import CoCoWorldModel, WorldModelConfig

__all__ = ["save_checkpoint", "load_checkpoint", "load_weights", "read_checkpoint_config", "CheckpointError", "FORMAT_VERSION"]

FORMAT = "coco_rl-world-model"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, tampered with or does not match its config."""


def save_checkpoint(
    model: CoCoWorldModel, path: str | os.PathLike, *, training: dict[str, Any] | None = None, overwrite: bool = True
) -> Path:
    """Write ``model`` to the folder ``path`` atomically; ``training`` is free-form JSON metadata."""
    path = Path(path)
    with atomic_directory(path, overwrite=overwrite) as tmp:
        state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS))
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "model": model.config.to_dict(),
            "training": training or {},
            "weights_sha256": sha256_file(tmp / WEIGHTS),
        }
        write_json(tmp / CONFIG, meta, sort_keys=True)
    return path


def read_checkpoint_config(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed ``config.json`` of a checkpoint (checked for format)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    if not path.is_dir():
        raise CheckpointError(f"{path} is a file; a checkpoint is a folder with {WEIGHTS} and {CONFIG}")
    cfg_path = path / CONFIG
    meta = read_json(cfg_path, error=CheckpointError, what="checkpoint config")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_path} is not a coco_rl world-model config (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{cfg_path}: format_version {meta.get('format_version')!r}, this library reads {FORMAT_VERSION}")
    return meta


def _checked_weights(path: Path, meta: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The weights of the checkpoint ``path`` (CPU), after their SHA-256 check against ``meta``."""
    weights = path / WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"checkpoint weights missing: {weights}")
    digest = sha256_file(weights)
    if digest != meta.get("weights_sha256"):
        raise CheckpointError(f"{weights} fails its SHA-256 check (truncated or altered); the config records {meta.get('weights_sha256')}")
    try:
        return load_file(str(weights), device="cpu")
    except (SafetensorError, OSError) as err:
        raise CheckpointError(f"{weights} is not a readable safetensors file: {err}") from None


def _config(path: Path, meta: dict[str, Any]) -> WorldModelConfig:
    try:
        return WorldModelConfig.from_dict(meta["model"])
    except (KeyError, ValueError, TypeError) as err:
        raise CheckpointError(f"{path / CONFIG}: cannot build the model config: {err}") from None


def load_checkpoint(path: str | os.PathLike, *, device: torch.device | str | None = None) -> CoCoWorldModel:
    """Rebuild a :class:`CoCoWorldModel` from a checkpoint folder (eval mode)."""
    path = Path(path)
    meta = read_checkpoint_config(path)
    config = _config(path, meta)
    state = _checked_weights(path, meta)
    model = CoCoWorldModel(config)
    check_state_dict(state, model.state_dict(), str(path / WEIGHTS), target="its config", error=CheckpointError)
    model.load_state_dict(state)
    model.training_metadata = meta.get("training", {})
    if device is not None:
        model.to(device)
    return model.eval()


def load_weights(model: CoCoWorldModel, path: str | os.PathLike) -> CoCoWorldModel:
    """Load the checkpoint ``path`` into ``model`` in place (its device and mode stay), with
    the checks of :func:`load_checkpoint`; ``model``'s config must be the checkpoint's (the
    error names the fields that differ). Builds no model, so draws nothing from the global
    random generator (a resumed run's stream stays the uninterrupted one's).

    Examples:
        >>> import tempfile
        >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig, save_checkpoint
        >>> a, b = CoCoWorldModel(WorldModelConfig.preset("tiny")), CoCoWorldModel(WorldModelConfig.preset("tiny"))
        >>> path = save_checkpoint(a, tempfile.mkdtemp() + "/ckpt")
        >>> all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), load_weights(b, path).state_dict().values()))
        True
        >>> load_weights(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2)), path)
        Traceback (most recent call last):
        ...
        coco_rl.models.checkpoint.CheckpointError: .../ckpt holds another world model: transformer.max_frames=11 there, 3 here
    """
    path = Path(path)
    meta = read_checkpoint_config(path)
    saved, wanted = flatten(_config(path, meta)), flatten(model.config)
    diff = differing_options(saved, wanted)
    if diff:
        raise CheckpointError(f"{path} holds another world model: "
                              + ", ".join(f"{k}={a!r} there, {b!r} here" for k, (a, b) in diff.items()))
    state = _checked_weights(path, meta)
    check_state_dict(state, model.state_dict(), str(path / WEIGHTS), target="the model", error=CheckpointError)
    model.load_state_dict(state)
    return model


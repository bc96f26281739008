"""Resumable training state without pickles (the main job's ``train_state``, the RL runner's
checkpoints): safetensors for tensors, JSON for the rest.

A checkpoint is one folder written atomically (:func:`coco_rl.io.atomic_directory`: built
under a temporary name, then renamed), so an interrupted save leaves the previous
checkpoint intact. Optimiser states are split into their tensors (safetensors) and their
hyperparameters (JSON); replay buffers are TensorDict memmaps
(:func:`~coco_rl.rl.replay.save_storage`), read back with ``allow_pickle=False``.

Examples:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from coco_rl.training.state import load_optimizer, save_optimizer
    >>> net = torch.nn.Linear(2, 1)
    >>> opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    >>> net(torch.ones(1, 2)).sum().backward(); opt.step()
    >>> folder = Path(tempfile.mkdtemp())
    >>> save_optimizer(opt, folder, "adam")
    >>> fresh = torch.optim.Adam(net.parameters(), lr=5.0)
    >>> load_optimizer(fresh, folder, "adam")
    >>> fresh.param_groups[0]["lr"], torch.equal(fresh.state[net.weight]["exp_avg"], opt.state[net.weight]["exp_avg"])
    (0.001, True)
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from ..io import read_json, write_json

__all__ = ["save_tensors", "load_tensors", "save_optimizer", "load_optimizer", "rng_state", "set_rng_state"]


def save_tensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike) -> None:
    """``{name: tensor}`` -> a safetensors file (moved to CPU, made contiguous)."""
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path))


def load_tensors(path: str | os.PathLike, device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    """A safetensors file -> ``{name: tensor}`` on ``device`` (default CPU)."""
    return load_file(str(path), device=str(device) if device is not None else "cpu")


def save_optimizer(opt: torch.optim.Optimizer, folder: str | os.PathLike, name: str) -> None:
    """``folder/<name>.safetensors`` (per-parameter state) and ``folder/<name>.json`` (groups)."""
    folder = Path(folder)
    sd = opt.state_dict()
    tensors = {}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            tensors[f"{idx}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
    save_tensors(tensors, folder / f"{name}.safetensors")
    write_json(folder / f"{name}.json", {"param_groups": sd["param_groups"]})


def load_optimizer(opt: torch.optim.Optimizer, folder: str | os.PathLike, name: str) -> None:
    """Restore what :func:`save_optimizer` wrote into ``opt`` (same parameter layout)."""
    folder = Path(folder)
    groups = read_json(folder / f"{name}.json", what=f"optimizer {name}")["param_groups"]
    saved = [len(g["params"]) for g in groups]
    wanted = [len(g["params"]) for g in opt.param_groups]
    if saved != wanted:
        raise ValueError(f"{folder}/{name}: optimiser parameter groups of sizes {saved}, this run has {wanted}: "
                         "the checkpoint is of another model; resume=false or delete it")
    device = opt.param_groups[0]["params"][0].device if opt.param_groups and opt.param_groups[0]["params"] else None
    state: dict[int, dict] = {}
    for key, value in load_tensors(folder / f"{name}.safetensors", device).items():
        idx, field = key.split(".", 1)
        # Adam keeps ``step`` on the CPU unless capturable; load_state_dict casts the rest
        state.setdefault(int(idx), {})[field] = value.cpu() if field == "step" else value
    opt.load_state_dict({"state": state, "param_groups": groups})


def rng_state() -> dict[str, torch.Tensor]:
    """The global torch generator's state (CPU, and the current CUDA device when there is one)."""
    out = {"rng.cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["rng.cuda"] = torch.cuda.get_rng_state()
    return out


def set_rng_state(tensors: dict[str, torch.Tensor]) -> None:
    if "rng.cpu" in tensors:
        torch.set_rng_state(tensors["rng.cpu"].to(torch.uint8).cpu())
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"].to(torch.uint8).cpu())

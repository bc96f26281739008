"""The resumable train state of a run (the main job's ``<out>/train_state``, the RL runner's
``<out>/state``): one folder, written atomically, never pickled, checked against the run's
config when it is read back.

A train state is a folder::

    state.json                  {"format", "format_version", "config": the run's options,
                                 "parts": what the folder holds, ...the run's progress (JSON)}
    <model>/                    a world-model checkpoint (coco_rl.models.checkpoint)
    <tensors>.safetensors       named tensors (an agent's weights, generator states, ...)
    optim_<name>.safetensors    an optimiser's per-parameter state,
    optim_<name>.json           and its parameter groups
    <folder>/                   what a caller's writer puts there (replay storages)

:func:`save_train_state` builds it under a temporary name and renames it when complete
(:func:`coco_rl.io.atomic_directory`), so an interrupted save leaves the previous state
intact. :func:`read_train_state` refuses a state written by another configuration, naming
each option that differs (options that only say where or how long a run goes are the
caller's ``ignore``), then hands out its parts. Model weights go through the checkpoint
module (:func:`~coco_rl.models.checkpoint.load_weights`: loaded in place, so reading a
state draws nothing from the global random generator).

Examples:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> net = torch.nn.Linear(2, 1)
    >>> opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    >>> net(torch.ones(1, 2)).sum().backward(); opt.step()
    >>> path = Path(tempfile.mkdtemp()) / "state"
    >>> _ = save_train_state(path, config={"seed": 0, "out": "a"}, progress={"step": 1},
    ...                      tensors={"net": net.state_dict()}, optimizers={"adam": opt})
    >>> state = read_train_state(path, config={"seed": 0, "out": "b"}, ignore=("out",))
    >>> fresh = torch.optim.Adam(net.parameters(), lr=5.0)
    >>> state.load_optimizer("adam", fresh)
    >>> state.progress["step"], fresh.param_groups[0]["lr"], torch.equal(state.tensors("net")["bias"], net.bias)
    (1, 0.001, True)
    >>> read_train_state(path, config={"seed": 1, "out": "a"})
    Traceback (most recent call last):
    ...
    ValueError: .../state was written by another configuration (seed=0 there, 1 here); resume=false with another out=, or the same options
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from safetensors.torch import load_file, save_file

from .cli import flatten_dict
from .io import atomic_directory, differing_options, read_json, write_json
from .models.checkpoint import load_weights, save_checkpoint

__all__ = ["save_train_state", "read_train_state", "TrainState", "config_differences", "save_tensors", "load_tensors",
           "save_optimizer", "load_optimizer", "rng_state", "set_rng_state", "FORMAT_VERSION"]

FORMAT = "coco_rl-train-state"
FORMAT_VERSION = 1
STATE = "state.json"
_PART_KINDS = ("models", "tensors", "optimizers", "folders")
_RESERVED = ("format", "format_version", "config", "parts")


def save_tensors(tensors: Mapping[str, torch.Tensor], path: str | os.PathLike) -> None:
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
                         "the state is of another model; resume=false or delete it")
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


def set_rng_state(tensors: Mapping[str, torch.Tensor]) -> None:
    """Restore what :func:`rng_state` returned (entries it lacks are left as they are)."""
    if "rng.cpu" in tensors:
        torch.set_rng_state(tensors["rng.cpu"].to(torch.uint8).cpu())
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"].to(torch.uint8).cpu())


def _as_json(config: Mapping[str, Any]) -> dict[str, Any]:
    # what the config reads as once written (tuples become lists), so a round trip is no difference
    return json.loads(json.dumps(dict(config), default=str))


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any], *, ignore=(),
                       defaults: Mapping[str, Any] | None = None) -> str:
    """The options (nested ones as dotted keys) on which a state's ``saved`` config and the
    ``current`` one disagree, as ``"key=old there, new here"`` joined by commas; ``""``
    when they agree. ``ignore`` names the flat keys that may differ; an option ``saved``
    lacks reads as its value in ``defaults`` (an option added since ran at its default).

    Examples:
        >>> config_differences({"lr": 1e-3, "net": {"depth": 2}}, {"lr": 1e-3, "net": {"depth": 4}})
        'net.depth=2 there, 4 here'
        >>> config_differences({"lr": 1e-3}, {"lr": 1e-3, "seed": 0}, defaults={"seed": 0})
        ''
    """
    flat_defaults = flatten_dict(_as_json(defaults)) if defaults is not None else None
    diff = differing_options(flatten_dict(_as_json(saved)), flatten_dict(_as_json(current)), ignore=ignore,
                             defaults=flat_defaults)
    return ", ".join(f"{k}={a!r} there, {b!r} here" for k, (a, b) in diff.items())


def save_train_state(path: str | os.PathLike, *, config: Mapping[str, Any], progress: Mapping[str, Any],
                     models: Mapping[str, torch.nn.Module] | None = None,
                     tensors: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
                     optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
                     folders: Mapping[str, Callable[[Path], None]] | None = None) -> Path:
    """Write a train state to the folder ``path`` atomically, replacing the one there.

    Args:
        config: the run's options (JSON): what :func:`read_train_state` checks.
        progress: the run's counters and history (JSON), at the top level of ``state.json``.
        models: world models, each written as a checkpoint folder of its name.
        tensors: groups of named tensors, each a ``<name>.safetensors``.
        optimizers: each written as ``optim_<name>.safetensors`` and ``optim_<name>.json``.
        folders: ``name -> writer``: each writer fills the folder ``<path>/<name>`` it is given.
    """
    clash = sorted(set(progress) & set(_RESERVED))
    if clash:
        raise ValueError(f"progress keys {clash} are the train state's own; rename them")
    parts = {"models": dict(models or {}), "tensors": dict(tensors or {}), "optimizers": dict(optimizers or {}),
             "folders": dict(folders or {})}
    with atomic_directory(path, overwrite=True) as tmp:
        for name, model in parts["models"].items():
            save_checkpoint(model, tmp / name, training={"train_state": str(path)})
        for name, group in parts["tensors"].items():
            save_tensors(group, tmp / f"{name}.safetensors")
        for name, opt in parts["optimizers"].items():
            save_optimizer(opt, tmp, f"optim_{name}")
        for name, write in parts["folders"].items():
            write(tmp / name)
        write_json(tmp / STATE, {"format": FORMAT, "format_version": FORMAT_VERSION, "config": _as_json(config),
                                 "parts": {kind: sorted(v) for kind, v in parts.items()}, **progress})
    return Path(path)


class TrainState:
    """A train state read back by :func:`read_train_state`: ``progress`` (what the run saved
    beside its parts, JSON), ``config`` (the options it was written with) and its parts."""

    def __init__(self, path: Path, meta: dict[str, Any]):
        self.path = path
        self.config = meta["config"]
        self.parts = meta["parts"]
        self.progress = {k: v for k, v in meta.items() if k not in _RESERVED}

    def _part(self, kind: str, name: str) -> Path:
        if name not in self.parts.get(kind, ()):
            raise KeyError(f"{self.path} holds no {kind[:-1]} {name!r} (its {kind}: {self.parts.get(kind, [])})")
        return self.path / name

    def load_model(self, name: str, model: torch.nn.Module) -> None:
        """The world model ``name``'s weights into ``model`` (same config; checked)."""
        load_weights(model, self._part("models", name))

    def tensors(self, name: str, device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
        """The tensor group ``name``, on ``device`` (default CPU)."""
        return load_tensors(self._part("tensors", name).with_suffix(".safetensors"), device)

    def load_optimizer(self, name: str, opt: torch.optim.Optimizer) -> None:
        """The optimiser ``name``'s state into ``opt`` (same parameter groups; checked)."""
        self._part("optimizers", name)
        load_optimizer(opt, self.path, f"optim_{name}")

    def folder(self, name: str) -> Path:
        """The folder a writer of ``save_train_state(folders=...)`` filled."""
        return self._part("folders", name)


def read_train_state(path: str | os.PathLike, *, config: Mapping[str, Any], ignore=(),
                     defaults: Mapping[str, Any] | None = None) -> TrainState:
    """The train state at ``path``, checked to be in this library's format and to have been
    written with ``config`` (up to the flat keys in ``ignore``; ``defaults`` fills options
    the state predates): a ``ValueError`` names each differing option otherwise."""
    path = Path(path)
    meta = read_json(path / STATE, what="train state")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is a train state of an earlier layout (no format {FORMAT!r} in {STATE}); it cannot "
                         "be converted: finish that run with the coco_rl version that wrote it, or start afresh "
                         f"(resume=false with another out=, or delete {path})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path / STATE}: format_version {meta.get('format_version')!r}, this library reads {FORMAT_VERSION}")
    diff = config_differences(meta["config"], config, ignore=ignore, defaults=defaults)
    if diff:
        raise ValueError(f"{path} was written by another configuration ({diff}); "
                         "resume=false with another out=, or the same options")
    return TrainState(path, meta)

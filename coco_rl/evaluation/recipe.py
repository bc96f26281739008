"""``recipes/eval_worldmodel.py``: a checkpoint and a dataset -> the metrics table, JSON and a
PNG grid of true vs predicted rollouts.

Datasets: a Mini-SSMB folder (branch-form ARC, DE, PSNR, SSIM), a trajectory dataset
folder (MetaWorld collections, converted files: delta-form ARC, DE, PSNR, SSIM, LPIPS,
FVD), or raw BAIR / RoboNet / VP2 files (``format=...``), converted on the fly into
``<out>/dataset`` first. On a MetaWorld collection ``simulator_branches=true`` scores the
checkpoint in branch form instead, against the simulator's true futures under the factual,
the inverse and the zero actions (:mod:`coco_rl.evaluation.simulator_reference`).

Examples:
    >>> from coco_rl.evaluation.recipe import parse_eval_args
    >>> cfg = parse_eval_args(["checkpoint=ckpt", "data=data/metaworld", "samples=4", "aggregate=mean"])
    >>> cfg.samples, cfg.aggregate, cfg.lpips
    (4, 'mean', 'auto')
    >>> parse_eval_args(["data=x"])
    Traceback (most recent call last):
    ...
    ValueError: checkpoint= is required
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence


from ..data import MiniSSMB, open_dataset
from ..data.storage import DatasetError
from ..io import write_json
from ..loggers import check_logger, log_scalars, make_logger
from ..models import load_checkpoint
from ..models.transformer import READOUTS
from ..cli import apply_overrides, split_pairs
from . import branch, delta, spread_indices
from .simulator_reference import (branch_form, branch_scores, load_branches, save_branches, simulator_branches,
                                  simulator_reference)

__all__ = ["EvalConfig", "parse_eval_args", "evaluate_checkpoint"]


@dataclass
class EvalConfig:
    """Options of ``recipes/eval_worldmodel.py`` (``key=value``)."""

    checkpoint: str = ""
    """World-model checkpoint folder (written by the training recipe)."""
    data: str = ""
    """A Mini-SSMB or trajectory dataset folder, or raw files (path or glob) with ``format=``."""
    format: str = ""
    """Raw input format: ``bair`` | ``bair-npz`` | ``robonet`` | ``vp2`` (empty: ``data`` is a dataset folder)."""
    split: str = "test"
    """Split to evaluate: ``test`` (reported figures) or ``val`` (choosing settings); a dataset without it is an error."""
    horizon: int = 4
    """Rollout steps per clip (trajectory datasets; Mini-SSMB branches are one step)."""
    max_clips: int = 0
    """Evaluate this many clips / states, evenly spread (0: all)."""
    samples: int = 1
    """Sampled rollouts per clip for the video metrics (1: the greedy rollout)."""
    aggregate: str = "best"
    """``best`` (best of N per video, as iVideoGPT reports) or ``mean`` over the N samples."""
    temperature: float = 1.0
    """Sampling temperature when ``samples > 1``."""
    readout: str = ""
    """Greedy readout: ``argmax``, ``mean`` (each FSQ digit's expectation, rounded) or empty (the checkpoint's)."""
    lpips: str = "auto"
    """``alex`` | ``vgg`` | ``none`` | ``auto`` (AlexNet when its backbone weights are found)."""
    fvd: str = "auto"
    """``true`` | ``false`` | ``auto`` (when the I3D weights are found and clips are long enough)."""
    image_size: int = 64
    """Frame size raw files are resized to."""
    grid_clips: int = 4
    """Clips / states shown in the PNG grid (Mini-SSMB: half of them blocked forward moves, ``branch.grid_indices``)."""
    simulator_branches: bool = False
    """MetaWorld collections: branch-form ARC against the simulator's futures under the factual, inverse and
    zero actions (each test episode replayed in MetaWorld: needs the ``metaworld`` extra, ``MUJOCO_GL=egl``)."""
    tasks: str = ""
    """With ``simulator_branches``: only these tasks' clips, comma-separated (empty: every task)."""
    branches_cache: str = ""
    """With ``simulator_branches``: the file the branches are written to once and read back from
    (empty: ``<out>/branches_<horizon>_<max_clips or all>[_<tasks>].safetensors``)."""
    out: str = "outputs/eval_worldmodel"
    device: str = "cpu"
    progress: bool = True
    logger: str = "csv"
    """Where the metrics also go: ``csv`` (``<out>/logs/``), ``tensorboard``, ``wandb`` or ``mlflow`` (TorchRL's loggers)."""


def parse_eval_args(argv: Sequence[str]) -> EvalConfig:
    cfg = apply_overrides(EvalConfig(), split_pairs(argv), skip=())
    if not cfg.checkpoint:
        raise ValueError("checkpoint= is required")
    if not cfg.data:
        raise ValueError("data= is required (a dataset folder, or raw files with format=)")
    check_logger(cfg.logger)
    if cfg.aggregate not in ("best", "mean"):
        raise ValueError(f"aggregate={cfg.aggregate!r}: choose best or mean")
    if cfg.lpips not in ("auto", "alex", "vgg", "none"):
        raise ValueError(f"lpips={cfg.lpips!r}: choose auto, alex, vgg or none")
    if cfg.fvd not in ("auto", "true", "false"):
        raise ValueError(f"fvd={cfg.fvd!r}: choose auto, true or false")
    if cfg.readout not in ("", *READOUTS):
        raise ValueError(f"readout={cfg.readout!r}: choose {', '.join(READOUTS)}, or empty for the checkpoint's own")
    if not cfg.simulator_branches and (cfg.tasks or cfg.branches_cache):
        raise ValueError(f"tasks={cfg.tasks!r} / branches_cache={cfg.branches_cache!r} apply with simulator_branches=true")
    if cfg.simulator_branches and (cfg.format or cfg.samples != 1):
        raise ValueError(f"simulator_branches=true scores the greedy rollouts on a MetaWorld collection folder: "
                         f"drop format={cfg.format!r} and samples={cfg.samples}")
    return cfg


def _open(cfg: EvalConfig, out: Path):
    root = Path(cfg.data)
    if cfg.format:
        from ..data.readers.convert import convert

        root = out / "dataset"
        if not (root / "metadata.json").exists():
            convert(cfg.format, cfg.data, root, split="random", test_fraction=0.0, image_size=cfg.image_size,
                    progress=cfg.progress)
        cfg.split = "train"  # every converted trajectory is evaluation data here
    meta_path = root / "metadata.json"
    if not meta_path.is_file():
        raise DatasetError(f"data={cfg.data}: no dataset at {root} ({meta_path} not found); "
                           "for raw BAIR / RoboNet / VP2 files pass format=")
    dataset = open_dataset(root, cfg.split, needed_by=f"split={cfg.split}")
    return dataset, isinstance(dataset, MiniSSMB)


def _lpips(cfg: EvalConfig, notes: list):
    if cfg.lpips == "none":
        return None
    from ..metrics.lpips import LPIPS

    net = "alex" if cfg.lpips == "auto" else cfg.lpips
    try:
        return LPIPS(net=net, device=cfg.device)
    except FileNotFoundError as err:
        if cfg.lpips == "auto":
            notes.append(f"LPIPS skipped: {err}")
            return None
        raise


def _fvd(cfg: EvalConfig, notes: list, frames: int):
    if cfg.fvd == "false":
        return None
    from ..metrics.fvd import fvd
    from ..metrics.i3d import I3D_MIN_FRAMES, I3DFeatures

    if frames < I3D_MIN_FRAMES:
        msg = (f"FVD needs videos of at least {I3D_MIN_FRAMES} frames (16 by convention); context + horizon "
               f"gives {frames}: raise horizon=")
        if cfg.fvd == "auto":
            notes.append(f"FVD skipped: {msg}")
            return None
        raise ValueError(msg)
    try:
        model = I3DFeatures(device=cfg.device)
    except FileNotFoundError as err:
        if cfg.fvd == "auto":
            notes.append(f"FVD skipped: {err}")
            return None
        raise
    return lambda real, fake: fvd(real, fake, model=model)


def _actions(model) -> str:
    alg = model.algebra
    if alg.kind == "discrete":
        return f"{alg.n} discrete {model.config.algebra!r} actions {alg.names}"
    return f"{alg.n}-D continuous {model.config.algebra!r} actions"


SIMULATOR_COLUMNS = ("ARC_branch", "ARC_ref", "ARC_inv", "ARC_zero", "ceiling_ARC_branch")
"""The headline metrics of ``simulator_branches=true`` (``branch_scores``; chance 1/3)."""


def _simulator_form(cfg: EvalConfig, model, dataset, out: Path) -> dict:
    """``branch_scores`` of ``model`` against the simulator's branches of ``dataset`` (read
    from the cache file when it holds this dataset's, horizon's and tasks' branches), with
    the true simulator's own scores under ``"simulator"``."""
    tasks = [t for t in cfg.tasks.split(",") if t] or None
    tag = "" if tasks is None else "_" + "+".join(tasks)
    path = Path(cfg.branches_cache or out / f"branches_{cfg.horizon}_{cfg.max_clips or 'all'}{tag}.safetensors")
    if path.is_file():
        branches, check = load_branches(path)
        want = {"root": str(dataset.root), "split": dataset.split, "horizon": cfg.horizon, "tasks": tasks}
        differ = [f"{k} {check.get(k)!r} there, {v!r} here" for k, v in want.items() if check.get(k) != v]
        if differ:
            raise ValueError(f"{path} holds the branches of other clips ({', '.join(differ)}): "
                             "pass another branches_cache= or out=")
    else:
        branches, check = simulator_branches(dataset, horizon=cfg.horizon, max_clips=cfg.max_clips or None,
                                             tasks=tasks, progress=cfg.progress)
        save_branches(branches, check, path)
    table = branch_scores(model, branches, dataset, progress=cfg.progress)
    # the simulator's rollouts are the branches themselves: its branch form is the ceiling of the metric
    table["simulator"] = {"delta": simulator_reference(branches),
                          "branch": branch_form(branches["branches"], branches["branches"])}
    table.update(horizon=cfg.horizon, tasks=tasks, branches_file=str(path),
                 replay_max_abs_diff=check["replay_max_abs_diff"],
                 replay_frames_differing=check["replay_frames_differing"])
    return table


def evaluate_checkpoint(cfg: EvalConfig) -> dict:
    """Run the evaluation; writes ``<out>/metrics.json`` and ``<out>/rollouts.png``."""
    start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_checkpoint(cfg.checkpoint, device=cfg.device).eval()
    if cfg.readout:
        # switched on the loaded copy only: the checkpoint on disk keeps its own readout
        model.transformer.set_readout(cfg.readout)
    dataset, branches = _open(cfg, out)
    notes: list[str] = []
    if branches:
        if cfg.simulator_branches:
            raise ValueError(f"simulator_branches=true replays MetaWorld collections; {dataset.root} is a Mini-SSMB "
                             "dataset, whose branches are stored: drop simulator_branches")
        table, columns, grid = _branch_form(cfg, model, dataset, out)
    else:
        if model.algebra.kind != "continuous" or model.algebra.n != dataset.action_dim:
            raise ValueError(f"checkpoint={cfg.checkpoint} takes {_actions(model)}; the trajectory dataset {dataset.root} "
                             f"has {dataset.action_dim}-D continuous actions: evaluate a model trained on such actions")
        c = model.config.context_frames
        clips = dataset.clips(c - 1 + cfg.horizon)
        if cfg.simulator_branches:
            table, columns = _simulator_form(cfg, model, dataset, out), SIMULATOR_COLUMNS
            table["form"] = "simulator_branches"
        else:
            table = delta.evaluate(
                model, dataset, horizon=cfg.horizon, clips=clips, max_clips=cfg.max_clips or None,
                samples=cfg.samples, aggregate=cfg.aggregate, temperature=cfg.temperature,
                lpips=_lpips(cfg, notes), fvd=_fvd(cfg, notes, c + cfg.horizon), progress=cfg.progress,
            )
            columns = delta.COLUMNS + tuple(k for k in ("LPIPS", "FVD") if k in table)
            table["form"] = "delta"
        grid = delta.save_grid(model, dataset, clips[spread_indices(len(clips), cfg.grid_clips)], out / "rollouts.png")
    table["readout"] = model.transformer.config.readout
    result = {"metrics": table, "columns": list(columns), "notes": notes, "config": asdict(cfg),
              "dataset": str(dataset.root), "split": dataset.split, "seconds": time.perf_counter() - start,
              "grid": str(grid)}
    write_json(out / "metrics.json", result, default=float)
    log_scalars(make_logger(cfg.logger, out), "eval", table)
    return result


def _branch_form(cfg: EvalConfig, model, dataset, out: Path) -> tuple[dict, tuple, Path]:
    """Mini-SSMB: branch-form ARC and DE on the stored branches; the table, its columns, the grid."""
    if model.algebra.kind != "discrete" or model.algebra.n != dataset.algebra.n:
        raise ValueError(f"checkpoint={cfg.checkpoint} takes {_actions(model)}; the Mini-SSMB dataset {dataset.root} "
                         f"has {dataset.algebra.n} discrete actions {dataset.algebra.names}: evaluate a minigrid model on it")
    idx = spread_indices(len(dataset), cfg.max_clips)
    table = branch.evaluate(model, dataset, idx, progress=cfg.progress)
    grid = branch.save_grid(model, dataset, branch.grid_indices(dataset, cfg.grid_clips, idx).tolist(), out / "rollouts.png")
    table["form"] = "branch"
    return table, branch.COLUMNS, grid

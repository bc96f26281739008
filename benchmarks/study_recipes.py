"""The recipes a study cell runs, as the study runner (``benchmarks/study.py``) sees them.

A recipe is a script under ``recipes/`` that takes ``key=value`` options and writes a
``metrics.json`` into its ``out=`` folder. For each, :class:`Recipe` says what the runner
needs and nothing more: the full config those options build (to tell whether a finished run
is the run asked for), where a finished run's ``metrics.json`` and an interrupted run's
saved state lie, the options that resume one, and the values a report reads from a
finished run.

Option names are data: dotted (``model.transformer.copy_logit``), as the recipes' parser
(:mod:`coco_rl.cli`) takes them. A run recorded before the configs were composed holds the
old flat names; each recipe compares it through its config's own translation (the alias
tables ``coco_rl.training.config.FLAT_NAMES`` and ``coco_rl.rl.mbpo.FLAT_NAMES``), so such a
run still counts as done.

Examples:
    >>> TRAIN = RECIPES["train_worldmodel"]
    >>> want = TRAIN.want(["loss.kind=baseline"])
    >>> TRAIN.differences(want, want)
    ''
    >>> TRAIN.differences({**want, "model.transformer.copy_logit": 6.0, "out": "elsewhere"}, want)
    'model.transformer.copy_logit=6.0 (now 0.0)'
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from coco_rl.cli import flatten, flatten_dict
from coco_rl.io import differing_options, read_json

__all__ = ["Recipe", "TrainWorldModel", "MBPOMetaWorld", "PlanWorldModel", "RECIPES", "option_pairs"]


def _text(value: Any) -> str:
    """A study option as the recipes' ``key=value`` parser reads it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(_text(v) for v in value)
    return str(value)


def option_pairs(options: Mapping[str, Any]) -> list[str]:
    """``{"steps": 800, "detach_heads": True}`` -> ``["steps=800", "detach_heads=true"]``."""
    return [f"{k}={_text(v)}" for k, v in options.items()]


class Recipe:
    """One recipe's interface to the runner; subclasses fill it in."""

    name = ""
    script = ""
    metrics_file = "metrics.json"
    """What the recipe writes into ``out=`` when it finishes."""
    bounds: tuple[float, float] | None = None
    """The range of the report's values (a rate's interval is printed clipped to it)."""

    def want(self, pairs: list[str]) -> Any:
        """What the recipe builds from ``pairs`` (compared with a recorded config)."""
        raise NotImplementedError

    def differences(self, recorded: Mapping[str, Any], want: Any) -> str:
        """``""`` when a run recorded with config ``recorded`` is the run ``want`` asks for,
        else the options that differ, as ``key=old (now new)`` joined by commas."""
        raise NotImplementedError

    def config_of(self, metrics: Mapping[str, Any]) -> Mapping[str, Any]:
        """The config a finished run's ``metrics.json`` records."""
        raise NotImplementedError

    def complete(self, metrics: Mapping[str, Any], want: Any) -> bool:
        """Whether the run got as far as ``want`` asks (a run stopped short is resumed)."""
        return True

    def state(self, folder: Path) -> Path:
        """Where an interrupted run under ``folder`` keeps its saved state."""
        raise NotImplementedError

    def state_config(self, state: Mapping[str, Any]) -> Mapping[str, Any] | None:
        """The config a saved state records (``None``: the recipe checks it on resume)."""
        return None

    LOCATIONS: Mapping[str, str] = {"out": "out"}
    """The runner's locations (``out``, ``data_dir``, ``tokenizer``, ``init``) the recipe takes -> its option names."""

    def location_pairs(self, locations: Mapping[str, str]) -> list[str]:
        """Where the run writes and reads, as options (and no progress bars: the runner shows its own)."""
        return [f"{self.LOCATIONS[k]}={v}" for k, v in locations.items() if k in self.LOCATIONS and v] + ["progress=false"]

    def resume_pairs(self, resuming: bool) -> list[str]:
        """Options that make the recipe continue from its saved state."""
        return ["resume=true"] if resuming else []

    def prepare(self, runner, cells: list) -> dict[str, str]:
        """Work shared by the cells about to run, done once first; returns locations they all take."""
        return {}

    def values(self, metrics: Mapping[str, Any], want: Any, report: Mapping[str, Any]) -> dict[str, float | None]:
        """A finished run's values, by report column (``None``: the run has none)."""
        raise NotImplementedError

    def curve(self, metrics: Mapping[str, Any]) -> list[tuple[float, float]] | None:
        """A finished run's learning curve, ``[(x, y), ...]`` (``None``: the recipe reports none)."""
        return None


class TrainWorldModel(Recipe):
    """``recipes/train_worldmodel.py``: the main job's defaults (the ``cpu`` preset) plus a cell's options."""

    name, script = "train_worldmodel", "recipes/train_worldmodel.py"
    LOCATIONS = {"out": "out", "data_dir": "data.dir", "tokenizer": "tokenizer.init", "init": "init"}
    # options that say where files live or how a run is shown, not what is trained (a preset's
    # name neither: the values it sets are compared one by one)
    IGNORED = (*LOCATIONS.values(), "progress", "resume", "save_every", "logger", "preset")
    METRICS = ("ARC_ref", "ARC_inv", "ARC_left", "ARC_right", "ARC_forward", "ARC_forward_free", "ARC_forward_blocked",
               "agent_kept_min", "agent_kept_forward", "DE", "PSNR")
    SAVE_EVERY = 250
    """Training steps between a run's saved train states: an interrupted cell loses at most these."""

    def want(self, pairs: list[str]) -> dict:
        """The dotted options of the config the recipe builds."""
        from coco_rl.training import parse_overrides

        return flatten(parse_overrides(pairs))

    def differences(self, recorded, want) -> str:
        from coco_rl.training import TrainConfig
        from coco_rl.training.config import recorded_options

        # a run recorded under the old flat names is read under the dotted ones
        old, new = _located(recorded_options(dict(recorded))), _located(flatten_dict(want))
        diff = differing_options(old, new, ignore=self.IGNORED, defaults=flatten(TrainConfig()))
        return ", ".join(f"{k}={a!r} (now {b!r})" for k, (a, b) in diff.items())

    def config_of(self, metrics):
        return metrics["meta"]["config"]

    def state(self, folder: Path) -> Path:
        return folder / "train_state" / "state.json"

    def state_config(self, state):
        return state["meta"]["config"]

    def resume_pairs(self, resuming: bool) -> list[str]:
        # every run saves its state, so that an interrupted one continues from its last save
        return ["resume=true", f"save_every={self.SAVE_EVERY}"]

    def prepare(self, runner, cells: list) -> dict[str, str]:
        """The study's shared tokenizer (``shared_tokenizer = true``): ``<out>/tokenizer``,
        trained first and alone from the first from-scratch cell's options, checked to be of
        every cell's architecture."""
        fresh = [c for c in cells if c.start_from is None]
        if not runner.study.shared_tokenizer or not fresh:
            return {}
        tokenizer = Path(runner.out) / "tokenizer"
        if not (tokenizer / "config.json").is_file():
            train_shared_tokenizer(runner, option_pairs(fresh[0].options), tokenizer)
        for cell in fresh:
            check_shared_tokenizer(tokenizer, option_pairs(cell.options))
        return {"tokenizer": str(tokenizer)}

    def values(self, metrics, want, report) -> dict[str, float | None]:
        final = metrics["final"]
        if report.get("evaluation") is not None:
            final = report["evaluation"]
        per = {f"ARC_{a}": v for a, v in final.get("ARC_per_action", {}).items()}
        per.update({f"agent_kept_{a}": v for a, v in final.get("agent_kept_per_action", {}).items()})
        values = {k: final.get(k, per.get(k)) for k in self.METRICS}
        values = {k: v for k, v in values.items() if v is not None}
        return {**values, "train_seconds": metrics["meta"]["train_seconds"]}


class MBPOMetaWorld(Recipe):
    """``recipes/mbpo_metaworld.py``: DrQ-v2 or MBPO on one MetaWorld task; its report reads the
    success rate at frame counts (``at``) and, with ``mean_from``, its mean over the later evaluations."""

    name, script = "mbpo_metaworld", "recipes/mbpo_metaworld.py"
    bounds = (0.0, 1.0)  # success rates

    def want(self, pairs: list[str]):
        from coco_rl.rl.config import parse_overrides

        return parse_overrides(pairs)

    def differences(self, recorded, want) -> str:
        from coco_rl.rl.runner import config_differences

        return config_differences(dict(recorded), want)  # a state of the old flat names is read under the new

    def config_of(self, metrics):
        if "config" not in metrics or "frames" not in metrics:
            raise ValueError("not a finished run's metrics.json (no 'config' or 'frames')")
        return metrics["config"]

    def complete(self, metrics, want) -> bool:
        return metrics["frames"] >= want.total_frames

    def state(self, folder: Path) -> Path:
        return folder / "state" / "state.json"

    def curve(self, metrics):
        return [(h["frames"], h["success_rate"]) for h in metrics["history"]]

    def values(self, metrics, want, report) -> dict[str, float | None]:
        history, frames = metrics["history"], want.total_frames
        reached = history[-1]["frames"]
        out = {}
        for at in report.get("at") or [frames]:
            rows = [h for h in history if h["frames"] <= at]
            out[f"success @ {at:,}"] = rows[-1]["success_rate"] if rows and reached >= at else None
        start = report.get("mean_from")
        if start is not None:
            later = [h["success_rate"] for h in history if start <= h["frames"] <= frames]
            out[f"success, mean {start:,}-{frames:,}"] = sum(later) / len(later) if later and reached >= frames else None
        return out


def train_shared_tokenizer(runner, pairs: list[str], tokenizer: Path) -> None:
    """Train ``pairs``' tokenizer alone (with every thread the jobs will use) into ``tokenizer``."""
    import shutil

    import torch

    from coco_rl.training import parse_overrides
    from coco_rl.training.trainer import train_tokenizer_only

    job = Path(runner.out) / ".tokenizer_job"
    shutil.rmtree(job, ignore_errors=True)
    cfg = parse_overrides([*pairs, f"out={job}", f"data.dir={runner.data_dir}", "progress=true"])
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, runner.threads * runner.jobs))
    try:
        trained = train_tokenizer_only(cfg)
    finally:
        torch.set_num_threads(threads)
    tokenizer.parent.mkdir(parents=True, exist_ok=True)
    trained.replace(tokenizer)  # the same file system: complete, then visible under its name
    shutil.rmtree(job, ignore_errors=True)


def check_shared_tokenizer(tokenizer: Path, pairs: list[str]) -> None:
    """Stop, naming both, when ``tokenizer`` is of another architecture than ``pairs``' runs
    (another study's tokenizer under the same ``--out``)."""
    from coco_rl.models import TokenizerConfig
    from coco_rl.training import parse_overrides
    from coco_rl.training.trainer import world_model_config

    # a tokenizer saved before a field existed was built as its default is
    have = {**dataclasses.asdict(TokenizerConfig()),
            **read_json(tokenizer / "config.json", error=SystemExit, what="a tokenizer")["model"]["tokenizer"]}
    want = dataclasses.asdict(world_model_config(parse_overrides(pairs), "minigrid").tokenizer)
    have["levels"], want["levels"] = list(have["levels"]), list(want["levels"])
    if have != want:
        raise SystemExit(f"{tokenizer} is a tokenizer {have}, the runs of this study need {want}: "
                         "give the study its own --out")


class PlanWorldModel(Recipe):
    """``recipes/plan_worldmodel.py``: goal-image planning with a checkpoint, the true simulator
    (``checkpoint=simulator``, MiniGrid) or a random policy (``checkpoint=random``)."""

    name, script, metrics_file = "plan_worldmodel", "recipes/plan_worldmodel.py", "results.json"
    bounds = (0.0, 1.0)  # success rates
    # options that place or show a cell, not what it plans
    IGNORED = ("out", "progress", "strips", "threads", "device")
    # options a task never reads: a cell run when their defaults were other values is still the same cell
    UNREAD = {"minigrid": ("max_steps", "expert_steps"),
              "metaworld": ("min_distance", "max_distance", "step_limit", "data", "train_seeds")}

    def want(self, pairs: list[str]) -> dict:
        from coco_rl.planning.recipe import parse_plan_args

        return _as_dict(parse_plan_args(pairs))

    def differences(self, recorded, want) -> str:
        from coco_rl.planning.recipe import RETIRED, PlanConfig

        unread = self.UNREAD["minigrid" if want["task"] == "minigrid" else "metaworld"]
        # a cell recorded while a retired option existed is the same cell where it was off
        recorded = {k: v for k, v in recorded.items() if not (k in RETIRED and v == RETIRED[k])}
        diff = differing_options(recorded, want, ignore=self.IGNORED + unread, defaults=_as_dict(PlanConfig()))
        return ", ".join(f"{k}={a!r} (now {b!r})" for k, (a, b) in diff.items())

    def config_of(self, metrics):
        return metrics["config"]

    def state(self, folder: Path) -> Path:
        return folder / "state.json"  # a planning cell is not resumable: it runs again whole

    def values(self, metrics, want, report) -> dict[str, float | None]:
        s = metrics["summary"]
        return {"success_rate": s["success_rate"], "goal_error_ratio": s.get("goal_error_ratio"),
                "seconds_per_decision": s["seconds_per_decision"]}


def _as_dict(cfg) -> dict:
    return cfg.to_dict() if hasattr(cfg, "to_dict") else dataclasses.asdict(cfg)


def _located(options: dict) -> dict:
    """``options`` with a dataset path read as its folder name: a study's ``data`` is
    ``{data_dir}/<name>``, and the data folder is a location (one run may be recorded from
    ``data``, another from ``/abs/data``), not an option."""
    data = options.get("data.name")
    return {**options, "data.name": Path(data).name} if isinstance(data, str) and "/" in data else options


RECIPES: dict[str, Recipe] = {r.name: r for r in (TrainWorldModel(), MBPOMetaWorld(), PlanWorldModel())}


def read_metrics(path: Path) -> dict:
    """A recipe's ``metrics.json`` (``SystemExit`` naming a corrupt one)."""
    return read_json(path, error=SystemExit, what=f"a finished run's {path.name}")

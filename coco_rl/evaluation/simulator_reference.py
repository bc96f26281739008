"""The true simulator as the predictor of the delta protocol, on a MetaWorld collection.

Delta-form ARC (``docs/metrics.md``) scores a model by the change it predicts from ``s_t``
under the factual actions and under their inverses. What the *true* dynamics score on the
same clips is the reference a model is measured against, and on MetaWorld it is not 1:
the hand follows its mocap target with a lag of about one agent step (at action repeat 4 a
one-step pulse moves it over the next three steps), so the change right after ``s_t`` is
mostly the motion already under way, which no action taken at ``t`` undoes; and the zero
action does not stop that motion either (the simulator's own drift energy is above 0).

:func:`simulator_branches` replays every test episode of a collection written by
:func:`coco_rl.data.metaworld.collect_metaworld` from its recorded seed and actions (and
checks that the replay reproduces the recorded frames). At the start ``s_t`` of each
evaluation clip it branches the simulator under the factual actions, their inverses
``I(a_t..a_{t+K-1})`` and the zero action, restoring the full MuJoCo state after each
branch. The clips are those of :func:`coco_rl.evaluation.delta.evaluate` with one context
frame: non-overlapping windows of ``K`` transitions, ``max_clips`` evenly spread.
:func:`simulator_reference` scores the true dynamics in delta form with the same metric
functions, overall and per step ``k``. :func:`branch_scores` scores a world model in branch
form against the three true futures (``docs/metrics.md``).

Examples:
    >>> from coco_rl.evaluation.simulator_reference import simulator_branches
    >>> simulator_branches("no/such/collection")   # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    DatasetError: no/such/collection/metadata.json is missing ...
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from ..actions import get_algebra
from ..data.storage import DatasetError
from ..data.trajectories import TrajectoryDataset
from ..frames import to_uint8
from ..metrics.controllability import arc_branch, arc_delta, drift_energy
from .common import spread_indices


def _copy(v):
    return v.copy() if isinstance(v, np.ndarray) else v


class _Snapshot:
    """The full MuJoCo state of a MetaWorld env and the counters its ``step`` reads."""

    def __init__(self, env):
        import mujoco

        mw = env._mw
        self._mujoco = mujoco
        # everything the integrator reads: time, qpos, qvel, act, warm start, controls,
        # applied forces, equality activations, mocap pose, user data
        self.spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.state = np.empty(mujoco.mj_stateSize(mw.model, self.spec))
        mujoco.mj_getState(mw.model, mw.data, self.state, self.spec)
        self.attrs = {k: _copy(getattr(mw, k)) for k in ("curr_path_length", "_prev_obs", "_last_stable_obs")
                      if hasattr(mw, k)}
        self.steps = env._steps

    def restore(self, env) -> None:
        mw = env._mw
        # no mj_forward here: the next mj_step recomputes everything derived, and an extra
        # forward pass perturbs the solver's state enough that a contact-rich replay
        # (coffee-push) drifts from the recording dozens of steps later
        self._mujoco.mj_setState(mw.model, mw.data, self.state, self.spec)
        for k, v in self.attrs.items():
            setattr(mw, k, _copy(v))
        env._steps = self.steps


def _rollout(env, actions: torch.Tensor) -> torch.Tensor:
    """Step ``env`` under ``actions [K, A]``: the ``K`` frames ``[K, 3, H, W]`` uint8."""
    frames = []
    for a in actions:
        out = env.step(TensorDict({"action": a.clamp(-1, 1)}, []))
        frames.append(out["next", "pixels"])
    return torch.stack(frames)


def _advance(env, action: torch.Tensor) -> None:
    """One recorded step without rendering (the replay between clip starts)."""
    a = action.clamp(-1, 1).numpy().astype(np.float32)
    for _ in range(env.action_repeat):
        env._obs = env._mw.step(a)[0]
    env._steps += 1


def _episodes(dataset: TrajectoryDataset):
    """``(episode index, episode, task name, episode seed)`` of every episode of the split, in order."""
    info = dataset.metadata.get("info", {})
    seeds = info.get("episode_seeds", {}).get(dataset.split)
    tasks = info.get("tasks")
    if dataset.source != "metaworld" or not seeds or not tasks:
        raise DatasetError(f"{dataset.root} is not a MetaWorld collection with recorded episode seeds "
                           f"(source {dataset.source!r}); write it with coco_rl.data.metaworld.collect_metaworld")
    seen: dict[int, int] = {}
    for i in range(dataset.n_episodes):
        ep = dataset.episode(i)
        k = int(ep["task"][0])
        j = seen.get(k, 0)
        seen[k] = j + 1
        yield i, ep, tasks[k], int(seeds[tasks[k]][j])


BRANCHES = ("ref", "inv", "zero")
"""The branches of a clip: the factual actions, their per-step inverses, the zero action."""


def _open(dataset: TrajectoryDataset | str | os.PathLike, split: str) -> TrajectoryDataset:
    """``dataset`` itself, or the split ``split`` of the trajectory dataset in that folder."""
    if isinstance(dataset, TrajectoryDataset):
        return dataset
    path = Path(dataset)
    if not (path / "metadata.json").is_file():
        raise DatasetError(f"{path}/metadata.json is missing: not a trajectory dataset")
    return TrajectoryDataset(path, split)


def _select_clips(dataset: TrajectoryDataset, horizon: int, tasks: Sequence[str] | None,
                  max_clips: int | None) -> torch.Tensor:
    """The ``horizon``-step clips ``[n, K]`` (storage indices, as ``delta.evaluate`` with
    ``C = 1``) of ``tasks``, thinned evenly to ``max_clips``."""
    clips = dataset.clips(horizon)
    if tasks is not None:
        names = list(dataset.metadata["info"].get("tasks", []))
        unknown = [t for t in tasks if t not in names]
        if unknown:
            raise ValueError(f"tasks {unknown} are not in {dataset.root}; its tasks are {names}")
        wanted_ids = torch.tensor([names.index(t) for t in tasks])
        clips = clips[torch.isin(dataset.data["task"][clips[:, 0]], wanted_ids)]
        if not len(clips):
            raise ValueError(f"{dataset.root}/{dataset.split} has no {horizon}-step clips of tasks {list(tasks)}")
    if max_clips is not None:
        clips = clips[spread_indices(len(clips), max_clips)]
    return clips


def _branch(env, actions: torch.Tensor, alg) -> tuple[torch.Tensor, torch.Tensor]:
    """Branch the simulator's current state under ``actions [K, A]``, their inverses and the
    zero action (:data:`BRANCHES` order), restoring the state after each: the branch actions
    ``[3, K, A]`` and futures ``[3, K, 3, H, W]``."""
    acts = torch.stack([actions, alg.inverse_action(actions)[0], alg.zero_action(actions)])  # (3, K, A)
    snap = _Snapshot(env)
    futures = []
    for branch_actions in acts:
        futures.append(_rollout(env, branch_actions))
        snap.restore(env)
    return acts, torch.stack(futures)


def _replay_episode(env, ep, begin: int, last: int, wanted: set[int], horizon: int, alg, rows: dict) -> tuple[int, int]:
    """Replay a reset episode's recorded actions up to step ``last``, branching at every clip
    start in ``wanted`` (storage indices; ``begin`` is the episode's first) into ``rows``.
    Returns the largest pixel difference between a replayed ``s_t`` and the recorded one, and
    how many of them differ."""
    worst, differing = 0, 0
    actions = ep["action"].float()
    for t in range(last + 1):
        if begin + t in wanted:
            frame = env._frame()  # s_t as replayed: it must be the recorded one
            diff = int((frame.int() - ep["pixels"][t].int()).abs().max())
            worst, differing = max(worst, diff), differing + (diff > 0)
            acts, futures = _branch(env, actions[t:t + horizon], alg)
            rows[begin + t] = (frame, ep["next", "pixels"][t:t + horizon], acts, futures)
        _advance(env, actions[t])
    return worst, differing


def _branch_table(clips: torch.Tensor, rows: dict) -> TensorDict:
    """The TensorDict ``[n]`` of :func:`simulator_branches` from the rows of each clip start."""
    picked = [rows[int(c[0])] for c in clips]
    return TensorDict({
        "clip": clips,
        "current": torch.stack([r[0] for r in picked]),
        "truth": torch.stack([r[1] for r in picked]),
        "actions": torch.stack([r[2] for r in picked]),
        "branches": torch.stack([r[3] for r in picked]),
    }, batch_size=[len(clips)])


def simulator_branches(
    dataset: TrajectoryDataset | str | os.PathLike,
    *,
    split: str = "test",
    horizon: int = 4,
    max_clips: int | None = None,
    tasks: Sequence[str] | None = None,
    progress: bool = True,
) -> tuple[TensorDict, dict]:
    """The true ``K``-step futures of every clip of a MetaWorld split under each of
    :data:`BRANCHES`, by replaying its episodes in the simulator.

    Args:
        dataset: a MetaWorld collection (a :class:`TrajectoryDataset` or its folder).
        split: the split opened when ``dataset`` is a folder.
        horizon: ``K``, steps per clip (as ``delta.evaluate``'s ``horizon``).
        max_clips: keep this many clips, evenly spread (``None``: all).
        tasks: only the clips of these tasks (``None``: every task of the collection), e.g.
            to judge a world model trained on one task (an MBPO run's).

    Returns:
        a TensorDict ``[n]`` with ``clip [K]`` (storage indices of the clip's transitions),
        ``current [3, H, W]`` (``s_t``), ``truth [K, 3, H, W]`` (the recorded future),
        ``actions [3, K, A]`` and ``branches [3, K, 3, H, W]`` (uint8; ``BRANCHES`` order),
        and the replay check: ``replay_max_abs_diff`` (the largest pixel difference
        between a replayed ``s_t`` and the recorded one: 0 when the replay is exact) and
        ``replay_frames_differing``.
    """
    dataset = _open(dataset, split)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    from ..envs.metaworld import MetaWorldPixelEnv

    info = dataset.metadata["info"]
    alg = get_algebra("metaworld")
    clips = _select_clips(dataset, horizon, tasks, max_clips)
    wanted = {int(c[0]) for c in clips}
    rows: dict[int, tuple] = {}
    worst, differing = 0, 0
    envs: dict[str, MetaWorldPixelEnv] = {}
    try:
        for i, ep, task, seed in tqdm(list(_episodes(dataset)), desc="simulator branches", disable=not progress):
            begin = int(dataset._starts[i])
            last = max((t for t in range(len(ep)) if begin + t in wanted), default=-1)
            if last < 0:
                continue
            if task not in envs:
                envs[task] = MetaWorldPixelEnv(task, image_size=int(info["image_size"]),
                                               max_steps=int(info["max_steps"]), camera=info["camera"],
                                               action_repeat=int(info.get("action_repeat", 1)))
            env = envs[task]
            env.set_seed(seed)
            env.reset()
            diff, n_differing = _replay_episode(env, ep, begin, last, wanted, horizon, alg, rows)
            worst, differing = max(worst, diff), differing + n_differing
    finally:
        for env in envs.values():
            env.close()
    check = {"replay_max_abs_diff": worst, "replay_frames_differing": differing, "horizon": horizon,
             "root": str(dataset.root), "split": dataset.split, "tasks": list(tasks) if tasks is not None else None}
    return _branch_table(clips, rows), check


def save_branches(branches: TensorDict, check: dict, path: str | os.PathLike) -> Path:
    """Write :func:`simulator_branches`' output to one safetensors file (temp file, then renamed)."""
    from safetensors.torch import save_file

    from ..io import atomic_file

    with atomic_file(path) as tmp:
        save_file({k: v.contiguous() for k, v in branches.items()}, str(tmp),
                  metadata={"check": json.dumps(check), "format": "coco_rl.simulator_branches"})
    return Path(path)


def load_branches(path: str | os.PathLike) -> tuple[TensorDict, dict]:
    """Read a :func:`save_branches` file (no unpickling)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no simulator branches file (write one with save_branches)")
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:
        raise DatasetError(f"{path} is not a readable safetensors file: {e}") from None
    if meta.get("format") != "coco_rl.simulator_branches" or set(tensors) != {"clip", "current", "truth", "actions", "branches"}:
        raise DatasetError(f"{path} is not a simulator branches file (keys {sorted(tensors)}, metadata {meta})")
    return TensorDict(tensors, batch_size=[len(tensors["clip"])]), json.loads(meta["check"])


def simulator_reference(branches: TensorDict) -> dict:
    """The true simulator's delta-form scores on the clips of ``branches``: ``ARC_ref``
    (1 when the replay is exact), ``ARC_inv``, ``DE``, ``DE_mse`` and per step ``k``
    (``ARC_inv_k``, ``DE_k``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> frames = lambda *s: torch.randint(0, 256, s, dtype=torch.uint8, generator=g)
        >>> truth = frames(2, 3, 3, 8, 8)                          # 2 clips, K = 3
        >>> branches = torch.stack([truth, frames(2, 3, 3, 8, 8), frames(2, 3, 3, 8, 8)], 1)
        >>> td = TensorDict({"clip": torch.zeros(2, 3, dtype=torch.long), "current": frames(2, 3, 8, 8),
        ...                  "truth": truth, "actions": torch.zeros(2, 3, 3, 4), "branches": branches}, [2])
        >>> ref = simulator_reference(td)
        >>> round(ref["ARC_ref"], 6), len(ref["ARC_inv_k"]), ref["n_clips"]   # the factual branch is the truth
        (1.0, 3, 2)
    """
    cur = branches["current"].float() / 255
    true = branches["truth"].float() / 255
    ref, inv, zero = (branches["branches"][:, j].float() / 255 for j in range(3))
    k_range = range(true.shape[1])
    arc = arc_delta(cur, true, ref, inv)
    de = drift_energy(cur, zero, true)
    per_k = [arc_delta(cur, true[:, k:k + 1], ref[:, k:k + 1], inv[:, k:k + 1]) for k in k_range]
    return {"ARC_ref": arc["arc_ref"], "ARC_inv": arc["arc_inv"], "DE": de["de"], "DE_mse": de["de_mse"],
            "ARC_inv_k": [p["arc_inv"] for p in per_k],
            "DE_k": [drift_energy(cur, zero[:, k:k + 1], true[:, k:k + 1])["de"] for k in k_range],
            "n_clips": len(branches)}


def branch_form(pred: torch.Tensor, branches: torch.Tensor) -> dict:
    """Branch-form ARC of rollouts ``pred`` against the true ``branches``, both
    ``[n, 3, K, 3, H, W]`` in :data:`BRANCHES` order, at every step ``k`` and on the whole
    ``K``-frame clip (the frames stacked along the height)."""
    inverse = [1, 0, -1]
    k_scores = [arc_branch(pred[:, :, k], branches[:, :, k], inverse, BRANCHES) for k in range(pred.shape[2])]
    def stacked(x):  # (n, 3, K, C, H, W) -> (n, 3, C, K * H, W): a clip as one tall frame
        return x.permute(0, 1, 3, 2, 4, 5).flatten(3, 4)

    clip = arc_branch(stacked(pred), stacked(branches), inverse, BRANCHES)
    return {"ARC_branch": clip["arc_ref"], **{f"ARC_{b}": clip["arc_per_action"][b] for b in BRANCHES},
            "ARC_branch_k": [s["arc_ref"] for s in k_scores], "n_excluded": clip["n_excluded_ref"]}


@torch.no_grad()
def branch_scores(model, branches: TensorDict, dataset: TrajectoryDataset, *, batch_size: int = 32,
                  progress: bool = True) -> dict:
    """Branch-form ARC of a world model on MetaWorld, judged against the simulator's branches.

    The model rolls out (greedy) from the context ending in each clip's ``s_t`` under each
    branch's actions; its ``K`` frames under branch ``b`` are **correct** when the true
    branch nearest to them (MAE over the clip's frames) is ``b`` (``docs/metrics.md``,
    branch form; ties split, identical true branches left out). ``ARC_branch`` is the mean
    over clips and the three branches (chance 1/3), ``ARC_ref`` / ``ARC_inv`` /
    ``ARC_zero`` per branch, ``ARC_branch_k`` on the single frames of step ``k``. The
    same decisions for the tokenizer's reconstruction of the true branches give
    ``ceiling_*``: what a model whose tokens were exactly right would score.
    """
    c = model.config.context_frames
    preds, recons = [], []
    for lo in tqdm(range(0, len(branches), batch_size), desc="branch rollouts", disable=not progress):
        part = branches[lo:lo + batch_size]
        ctx = dataset.context(part["clip"][:, 0], c)
        n, k = part["clip"].shape
        acts = part["actions"].flatten(0, 1)  # (n * 3, K, A)
        out = model.imagine(ctx.repeat_interleave(3, 0), acts)["pixels"]  # (n * 3, K, 3, H, W)
        preds.append(out.view(n, 3, k, *out.shape[2:]))
        true = part["branches"].flatten(0, 2)
        recons.append(to_uint8(model.decode(model.encode(true))).view(part["branches"].shape))
    pred, recon = torch.cat(preds), torch.cat(recons)
    ours, ceiling = branch_form(pred, branches["branches"]), branch_form(recon, branches["branches"])
    return {**ours, **{f"ceiling_{k}": v for k, v in ceiling.items() if k != "n_excluded"}, "n_clips": len(branches)}

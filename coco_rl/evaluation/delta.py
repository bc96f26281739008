"""Delta evaluation on trajectory datasets (MetaWorld, BAIR, RoboNet, VP2): only the factual
future is known, so controllability is measured in delta form (``docs/metrics.md``) and
quality on open-loop rollouts of the factual actions.

For each clip (``C`` context frames ending in ``s_t``, the next ``K`` actions and true
frames) the predictor rolls out greedily under the reference actions ``a_t..a_{t+K-1}``,
under their per-step inverses ``I(a_t)..I(a_{t+K-1})`` (in the same order) and under the
zero action: these give ARC (delta form) and DE. Where the algebra has no inverse for a
step, that step and the later ones of the clip leave ``ARC_inv`` and are counted in
``arc_inv_steps_excluded``. Video quality (PSNR, SSIM and, when given, LPIPS) is measured
on the reference rollout; with ``samples = N > 1`` the predictor also draws ``N`` sampled
rollouts (temperature ``temperature``) and every per-video score is aggregated over them
(``aggregate="best"``: best of N as iVideoGPT reports; ``"mean"``: the expectation). FVD
compares the set of true clips with the set of first samples. With a world model,
``PSNR_tokenizer`` is the PSNR of the tokenizer's own reconstruction of the true future:
the ceiling of the rollout's scores (and, since DE compares decoded frames with ``s_t``,
reconstruction error also shows up as drift).

The predictor is a world model (wrapped in :class:`WorldModelRollout`) or any callable
``predict(context, actions, *, temperature=0.0, generator=None) -> frames``: ``context``
is uint8 frames ``[n, C, 3, H, W]`` (or what its optional ``prepare_context(frames)``
returns, once per batch of clips), ``actions`` ``[n, K, A]``, and it returns ``[n, K, 3, H, W]``
frames, uint8 or float in [0, 1].

Examples:
    >>> import tempfile, torch
    >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories, TrajectoryDataset
    >>> from coco_rl.evaluation import delta
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> g = torch.Generator().manual_seed(0)
    >>> traj = make_trajectory(torch.randint(0, 255, (9, 3, 64, 64), dtype=torch.uint8, generator=g),
    ...                        torch.rand(8, 4, generator=g) * 2 - 1)
    >>> root = write_trajectories(tempfile.mkdtemp() + "/d", {"test": [traj]}, source="toy")
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", algebra="metaworld", horizon=2))
    >>> table = delta.evaluate(model, TrajectoryDataset(root, "test"), horizon=2, progress=False)
    >>> table["n_clips"], table["aggregate"], table["arc_inv_steps_excluded"], all(k in table for k in delta.COLUMNS)
    (4, 'greedy', 0, True)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch
from tqdm.auto import tqdm

from ..actions import ActionAlgebra, get_algebra
from ..metrics.controllability import (
    add_sums,
    arc_delta,
    arc_delta_from_sums,
    arc_delta_sums,
    drift_energy_from_sums,
    drift_energy_sums,
)
from ..metrics.video import aggregate_samples, psnr, ssim
from ..frames import to_uint8
from ..models.world_model import CoCoWorldModel
from ..viz import save_frame_grid
from .common import spread_indices

__all__ = ["COLUMNS", "WorldModelRollout", "clip_batch", "evaluate", "save_grid", "token_stability", "tokenizer_ceiling"]

COLUMNS = ("ARC_ref", "ARC_inv", "DE", "DE_mse", "PSNR", "SSIM")

Predictor = Callable[..., torch.Tensor]


class WorldModelRollout:
    """A world model as the delta evaluation's predictor: open-loop imagination from context
    tokens (encoded once per batch by :meth:`prepare_context`), decoded to uint8 frames."""

    def __init__(self, model: CoCoWorldModel):
        self.model = model

    @torch.no_grad()
    def prepare_context(self, frames: torch.Tensor) -> torch.Tensor:
        return self.model.encode(frames)

    @torch.no_grad()
    def __call__(self, context: torch.Tensor, actions: torch.Tensor, *, temperature: float = 0.0,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        # the one imagination path: past max_frames the model slides its window as the env does
        tokens = self.model.imagine(context, actions.to(self.model.device), temperature=temperature,
                                    generator=generator, decode=False)["tokens"]
        return to_uint8(self.model.decode(tokens)).cpu()


def _resolve(predictor, algebra, context_frames) -> tuple[Predictor, ActionAlgebra, int, CoCoWorldModel | None]:
    model = predictor if isinstance(predictor, CoCoWorldModel) else None
    if model is not None:
        algebra = model.algebra if algebra is None else algebra
        context_frames = model.config.context_frames if context_frames is None else context_frames
        predictor = WorldModelRollout(model)
    elif not callable(predictor):
        raise TypeError(f"predictor must be a CoCoWorldModel or a callable, got {type(predictor).__name__}")
    elif algebra is None or context_frames is None:
        raise ValueError("a predictor callable needs algebra= (the action algebra) and context_frames=")
    return predictor, get_algebra(algebra) if isinstance(algebra, str) else algebra, int(context_frames), model


def _rollout(predict: Predictor, context, actions: torch.Tensor, expected: tuple, **sampling) -> torch.Tensor:
    out = predict(context, actions, **sampling)
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != expected:
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ValueError(f"predictor returned {shape}, expected frames {expected} ([n, K, 3, H, W])")
    return to_uint8(out.cpu())  # uint8 passes through


def clip_batch(dataset, clips: torch.Tensor, context_frames: int) -> dict[str, torch.Tensor]:
    """Context frames, ``s_t``, actions and true future of clips given as ``[n, C - 1 + K]``
    storage indices (from :meth:`~coco_rl.data.TrajectoryDataset.clips`)."""
    data = dataset.data
    c = context_frames
    flat = clips.reshape(-1)
    pixels = data["pixels"][flat].reshape(*clips.shape, *data["pixels"].shape[1:])  # (n, C-1+K, 3, H, W)
    return {
        "context": pixels[:, :c],  # (n, C, 3, H, W)
        "current": pixels[:, c - 1],  # (n, 3, H, W)
        "actions": data["action"][clips[:, c - 1 :]],  # (n, K, A)
        "future": data["next", "pixels"][clips[:, c - 1 :].reshape(-1)].reshape(clips.shape[0], -1, *pixels.shape[2:]),
    }


def _check_actions(algebra: ActionAlgebra, dataset) -> None:
    if algebra.n != dataset.action_dim:
        raise ValueError(f"the action algebra takes {algebra.n}-D actions ({algebra.kind}); "
                         f"{dataset.root} has {dataset.action_dim}-D actions")


def _video_scores(pred: torch.Tensor, truth: torch.Tensor, lpips_fn) -> dict[str, torch.Tensor]:
    """Per-video scores ``[n]`` of uint8 rollouts ``[n, K, 3, H, W]`` (means over frames)."""
    n, k = truth.shape[:2]
    p, t = pred.flatten(0, 1), truth.flatten(0, 1)
    out = {"PSNR": psnr(p, t).view(n, k).mean(1), "SSIM": ssim(p, t).view(n, k).mean(1)}
    if lpips_fn is not None:
        out["LPIPS"] = lpips_fn(p, t).view(n, k).mean(1).cpu()
    return out


_HIGHER_IS_BETTER = {"PSNR": True, "SSIM": True, "LPIPS": False}


class _Tally:
    """What :func:`evaluate` adds up over batches of clips: the ARC and DE sums, each video
    score per clip, and (for FVD) the true and the first sampled videos."""

    def __init__(self):
        self.arc: dict = {}
        self.de: dict = {}
        self.scores: dict[str, list[torch.Tensor]] = {}
        self.real: list[torch.Tensor] = []
        self.fake: list[torch.Tensor] = []


def _select_clips(dataset, clips: torch.Tensor | None, c: int, horizon: int, max_clips: int | None) -> torch.Tensor:
    """The clips to score ``[n, C - 1 + K]``: the given ones, or every non-overlapping window,
    thinned evenly to ``max_clips``."""
    if clips is None:
        clips = dataset.clips(c - 1 + horizon)
    if clips.ndim != 2 or clips.shape[1] != c - 1 + horizon:
        raise ValueError(f"clips must be [n, {c - 1 + horizon}] (context {c}, horizon {horizon}), got {tuple(clips.shape)}")
    if max_clips is not None:
        clips = clips[spread_indices(len(clips), max_clips)]
    return clips


def _roll_out_branches(predict: Predictor, alg: ActionAlgebra, b: dict, ctx, tally: _Tally) -> torch.Tensor:
    """Roll out the reference actions, their inverses and the zero action; add the clips' ARC
    and DE sums to ``tally``. Returns the reference rollout ``[n, K, 3, H, W]``."""
    act = b["actions"]
    expected = tuple(b["future"].shape)
    # per step, in A's order: ŝ^inv_{t+k} = f(s_≤t, I(a_t), .., I(a_{t+k-1})); after a
    # step without an inverse the rollout is no longer I(A), so the rest of the clip is dropped
    inv, step_ok = alg.inverse_action(act)
    inv_valid = step_ok.long().cumprod(1).bool()
    pred_ref = _rollout(predict, ctx, act, expected)
    pred_inv = _rollout(predict, ctx, inv, expected)
    pred_zero = _rollout(predict, ctx, alg.zero_action(act), expected)
    add_sums(tally.arc, arc_delta_sums(b["current"], b["future"], pred_ref, pred_inv, inv_valid))
    add_sums(tally.de, drift_energy_sums(b["current"], pred_zero, b["future"]))
    return pred_ref


def _score_videos(tally: _Tally, b: dict, sampled: list[torch.Tensor], lpips, aggregate: str,
                  model: CoCoWorldModel | None) -> None:
    """Add each clip's video scores, aggregated over the ``sampled`` rollouts, and with a world
    model the tokenizer's own PSNR on the true future (the ceiling of every score)."""
    per = [_video_scores(p, b["future"], lpips) for p in sampled]
    if model is not None:
        recon = to_uint8(model.decode(model.encode(b["future"]))).cpu()
        n = len(b["future"])
        tally.scores.setdefault("PSNR_tokenizer", []).append(
            psnr(recon.flatten(0, 1), b["future"].flatten(0, 1)).view(n, -1).mean(1))
    for name in per[0]:
        stack = torch.stack([s[name] for s in per])  # (N, n)
        tally.scores.setdefault(name, []).append(aggregate_samples(stack, aggregate, _HIGHER_IS_BETTER[name]))


def _results_table(tally: _Tally, n_clips: int, horizon: int, samples: int, aggregate: str) -> dict:
    """The :data:`COLUMNS`, the other video scores and the counts behind them."""
    arc, de = arc_delta_from_sums(tally.arc), drift_energy_from_sums(tally.de)
    return {
        "ARC_ref": arc["arc_ref"],
        "ARC_inv": arc["arc_inv"],
        "DE": de["de"],
        "DE_mse": de["de_mse"],
        **{name: float(torch.cat(v).mean()) for name, v in tally.scores.items()},
        "n_clips": n_clips,
        "horizon": horizon,
        "arc_pairs": arc["n"],
        "arc_pairs_excluded": arc["n_excluded"],
        "arc_inv_pairs": arc["n_inv"],
        "arc_inv_steps_excluded": arc["n_inv_undefined"],
        "samples": samples,
        "aggregate": "greedy" if samples == 1 else aggregate,
    }


@torch.no_grad()
def evaluate(
    predictor: CoCoWorldModel | Predictor,
    dataset,
    *,
    horizon: int = 1,
    algebra: ActionAlgebra | str | None = None,
    context_frames: int | None = None,
    clips: torch.Tensor | None = None,
    max_clips: int | None = None,
    samples: int = 1,
    aggregate: str = "best",
    temperature: float = 1.0,
    lpips: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    fvd: Callable[[torch.Tensor, torch.Tensor], float] | None = None,
    batch_size: int = 64,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """ARC (delta form), DE, PSNR, SSIM (+ LPIPS, FVD when given) over a trajectory split.

    Args:
        predictor: a world model, or a callable (see the module docstring).
        dataset: a :class:`~coco_rl.data.TrajectoryDataset` split.
        horizon: ``K``, steps rolled out per clip.
        algebra: the action algebra giving the zero and inverse actions (a name or an
            object; default: the world model's; required for a callable).
        context_frames: ``C`` (default: the world model's; required for a callable).
        clips: ``[n, C - 1 + K]`` storage indices; default: every non-overlapping window.
        max_clips: keep this many clips, evenly spread (``None``: all).
        samples: ``N`` sampled rollouts per clip for the video scores (1: the greedy one).
        aggregate: ``"best"`` (best of N per video) or ``"mean"`` over the N samples.
        temperature: sampling temperature when ``samples > 1``.
        lpips: ``lpips(pred, truth) -> [n]`` on uint8 frames, e.g. :class:`~coco_rl.metrics.lpips.LPIPS`.
        fvd: ``fvd(real, fake) -> float`` on uint8 videos ``[n, T, 3, H, W]``.

    Returns:
        the :data:`COLUMNS` (plus ``LPIPS`` / ``FVD`` when given, ``PSNR_tokenizer`` for a
        world model) and the counts: ``n_clips``, ``arc_pairs`` (``(clip, k)`` pairs with a
        true change, behind ARC_ref), ``arc_pairs_excluded`` (no true change),
        ``arc_inv_pairs`` (behind ARC_inv) and ``arc_inv_steps_excluded`` (pairs whose
        inverse rollout met a step without an inverse).
    """
    if aggregate not in ("best", "mean"):
        raise ValueError(f"aggregate must be 'best' or 'mean', got {aggregate!r}")
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    predict, alg, c, model = _resolve(predictor, algebra, context_frames)
    _check_actions(alg, dataset)
    clips = _select_clips(dataset, clips, c, horizon, max_clips)
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    gen = torch.Generator(device=model.device if model is not None else "cpu").manual_seed(seed)
    prepare = getattr(predict, "prepare_context", None)
    tally = _Tally()
    for chunk in tqdm(clips.split(batch_size), desc="rollouts", disable=not progress):
        b = clip_batch(dataset, chunk, c)
        alg.validate(b["actions"])
        ctx = prepare(b["context"]) if prepare is not None else b["context"]
        pred_ref = _roll_out_branches(predict, alg, b, ctx, tally)
        if samples == 1:
            sampled = [pred_ref]
        else:
            expected = tuple(b["future"].shape)
            sampled = [_rollout(predict, ctx, b["actions"], expected, temperature=temperature, generator=gen)
                       for _ in range(samples)]
        _score_videos(tally, b, sampled, lpips, aggregate, model)
        if fvd is not None:
            tally.real.append(torch.cat([b["context"], b["future"]], 1))
            tally.fake.append(torch.cat([b["context"], sampled[0]], 1))
    if model is not None:
        model.train(was_training)
    table = _results_table(tally, len(clips), horizon, samples, aggregate)
    if fvd is not None:
        table["FVD"] = float(fvd(torch.cat(tally.real), torch.cat(tally.fake)))
    return table


@torch.no_grad()
def tokenizer_ceiling(tokenizer, dataset, horizon: int = 4, max_clips: int = 300, batch: int = 32) -> dict[str, float]:
    """What a tokenizer leaves of delta-form ARC_ref on ``dataset``'s clips: the score of the
    oracle that predicts the true future through it, ``D(E(s_{t+k}))`` (no world model on this
    tokenizer scores above ``ARC_ref_ceiling``), and the same measured from ``D(E(s_t))``
    (``ARC_ref_ceiling_recon``: how much of the true change the tokens carry at all).
    ``tokenizer`` has ``encode`` / ``decode`` (a :class:`~coco_rl.models.VideoTokenizer` or a
    world model); also returns the test PSNR of the reconstructed futures.

    Examples:
        >>> import tempfile, torch
        >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories, TrajectoryDataset
        >>> frames = torch.zeros(4, 3, 64, 64, dtype=torch.uint8)
        >>> frames[1:, :, :8, :8], frames[2:, :, 8:16, :8], frames[3:, :, 16:24, :8] = 200, 200, 200
        >>> root = write_trajectories(tempfile.mkdtemp() + "/d", {"test": [make_trajectory(frames, torch.zeros(3, 4))]},
        ...                           source="toy")
        >>> class Exact:  # a lossless tokenizer: the oracle is the truth
        ...     def encode(self, x): return x
        ...     def decode(self, x): return x.float() / 255
        >>> out = tokenizer_ceiling(Exact(), TrajectoryDataset(root, "test"), horizon=2)
        >>> out["clips"], round(out["ARC_ref_ceiling"], 6), round(out["ARC_ref_ceiling_recon"], 6)
        (1, 1.0, 1.0)
    """
    clips = dataset.clips(horizon)[:max_clips]
    if len(clips) == 0:
        raise ValueError(f"{dataset.root}: no clip of {horizon} steps in its {dataset.split} split")
    parts: dict[str, list] = {"current": [], "future": [], "oracle": [], "recon": []}
    for i in range(0, len(clips), batch):
        b = clip_batch(dataset, clips[i : i + batch], 1)
        parts["current"].append(b["current"])
        parts["future"].append(b["future"])
        parts["oracle"].append(to_uint8(tokenizer.decode(tokenizer.encode(b["future"]))))
        parts["recon"].append(to_uint8(tokenizer.decode(tokenizer.encode(b["current"]))))
    f = {k: torch.cat(v).float() / 255 for k, v in parts.items()}
    oracle = arc_delta(f["current"], f["future"], f["oracle"], f["oracle"])
    shift = (f["current"] - f["recon"])[:, None]  # the change measured from D(E(s_t)) instead of s_t
    oracle_recon = arc_delta(f["current"], f["future"], f["oracle"] + shift, f["oracle"] + shift)
    return {"clips": len(clips), "horizon": horizon, "ARC_ref_ceiling": float(oracle["arc_ref"]),
            "ARC_ref_ceiling_recon": float(oracle_recon["arc_ref"]),
            "PSNR_tokenizer": float(psnr(torch.cat(parts["oracle"]).flatten(0, 1), torch.cat(parts["future"]).flatten(0, 1)).mean())}


STABILITY_BINS = ((0, 1), (1, 8), (8, 32), (32, 256))
"""Bins of a patch's largest per-pixel change ``|s_{t+1} - s_t|`` (grey levels) in :func:`token_stability`."""


@torch.no_grad()
def token_stability(tokenizer, dataset, max_transitions: int = 128, stride: int = 7) -> dict:
    """How often a token changes from ``s_t`` to ``s_{t+1}``, overall and binned by how much
    its patch's pixels change (``STABILITY_BINS``, the largest change of any pixel of the
    patch in grey levels): a tokenizer whose tokens change where no pixel does makes the
    world model predict noise. For an FSQ tokenizer (one with ``fsq``), ``fsq_steps`` says
    how far the changed tokens move in digit space: the share that moves one level in one
    digit, the share that moves at most one level in every digit, and the mean number of
    digits that change. Transitions ``0, stride, 2 stride, ...`` of ``dataset``, at
    most ``max_transitions``; ``tokenizer`` has ``encode`` and ``tokens_per_frame``.

    Examples:
        >>> import tempfile, torch
        >>> from coco_rl.data.trajectories import make_trajectory, write_trajectories, TrajectoryDataset
        >>> frames = torch.zeros(3, 3, 64, 64, dtype=torch.uint8)
        >>> frames[1:, :, :8, :8] = 200  # one patch changes at the first step, none at the second
        >>> root = write_trajectories(tempfile.mkdtemp() + "/d", {"test": [make_trajectory(frames, torch.zeros(2, 4))]},
        ...                           source="toy")
        >>> class PatchMean:  # a token per 8x8 patch: its mean grey level
        ...     tokens_per_frame = 64
        ...     def encode(self, x): return x.float().mean(-3).unflatten(-1, (8, 8)).unflatten(-3, (8, 8)).mean((-1, -3)).flatten(-2).long()
        >>> out = token_stability(PatchMean(), TrajectoryDataset(root, "test"), stride=1)
        >>> out["transitions"], out["changed"], out["bins"]["[0, 1)"]["changed"], out["bins"]["[32, 256)"]
        (2, 0.0078125, 0.0, {'share': 0.0078125, 'changed': 1.0})
    """
    data = dataset.data
    idx = torch.arange(0, len(dataset), stride)[:max_transitions]
    if len(idx) == 0:
        raise ValueError(f"{dataset.root}: no transition in its {dataset.split} split")
    p0, p1 = data["pixels"][idx], data["next", "pixels"][idx]
    z0 = tokenizer.encode(p0[:, None])[:, 0].cpu()
    z1 = tokenizer.encode(p1[:, None])[:, 0].cpu()
    n = tokenizer.tokens_per_frame
    g = int(round(n ** 0.5))
    side = p0.shape[-1] // g
    delta = (p1.int() - p0.int()).abs().amax(-3)  # (T, H, W)
    patch = delta.view(-1, g, side, g, side).amax((2, 4)).flatten(1)  # (T, N)
    changed = z0 != z1
    bins = {}
    for lo, hi in STABILITY_BINS:
        sel = (patch >= lo) & (patch < hi)
        bins[f"[{lo}, {hi})"] = {"share": float(sel.float().mean()),
                                 "changed": float(changed[sel].float().mean()) if sel.any() else float("nan")}
    out = {"transitions": len(idx), "changed": float(changed.float().mean()), "bins": bins}
    fsq = getattr(tokenizer, "fsq", None)
    if fsq is not None and bool(changed.any()):
        # how far a changed token moves in FSQ digit space: a step of one level in one digit
        # is a near miss that a joint cross-entropy scores like any other wrong code
        step = (fsq.indices_to_digits(z1[changed]) - fsq.indices_to_digits(z0[changed])).abs()  # (n, d)
        out["fsq_steps"] = {"one_level_one_digit": float((step.sum(-1) == 1).float().mean()),
                            "at_most_one_level_per_digit": float((step.amax(-1) <= 1).float().mean()),
                            "digits_changed": float((step > 0).sum(-1).float().mean())}
    return out


@torch.no_grad()
def save_grid(predictor: CoCoWorldModel | Predictor, dataset, clips: torch.Tensor, path: str | os.PathLike, *,
              algebra: ActionAlgebra | str | None = None, context_frames: int | None = None) -> Path:
    """For each clip three rows: true frames, the rollout under the factual actions and the
    rollout under the zero action; columns: ``s_t`` then ``t+1 .. t+K``."""
    predict, alg, c, model = _resolve(predictor, algebra, context_frames)
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    b = clip_batch(dataset, clips, c)
    expected = tuple(b["future"].shape)
    ctx = predict.prepare_context(b["context"]) if hasattr(predict, "prepare_context") else b["context"]
    ref = _rollout(predict, ctx, b["actions"], expected)
    zero = _rollout(predict, ctx, alg.zero_action(b["actions"]), expected)
    if model is not None:
        model.train(was_training)
    rows, labels = [], []
    for i in range(len(clips)):
        for name, frames in (("true", b["future"][i]), ("pred", ref[i]), ("zero a", zero[i])):
            rows.append(torch.cat([b["current"][i][None], frames], 0))
            labels.append(f"{i}: {name}")
    k = b["future"].shape[1]
    return save_frame_grid(torch.stack(rows), path, row_labels=labels, col_labels=["s_t", *[f"t+{j + 1}" for j in range(k)]],
                           title="rollouts: truth, factual actions, zero action")

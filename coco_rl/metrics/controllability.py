"""Controllability metrics ARC (Action Response Consistency) and DE (Drift Energy).

The paper defers their definitions to an appendix that is not in its source; the
definitions here are this project's own, reconstructed from the paper's text and
tables (see ``docs/metrics.md``). Frames are float in [0, 1] (uint8 input is divided by
255), flattened over channels and pixels.

* :func:`arc_branch`: ground truth exists for every action (Mini-SSMB). A prediction made
  under action ``a`` is correct when its nearest true branch (MAE) is ``a``'s; a tie among
  ``n`` nearest branches counts ``1/n``.
* :func:`arc_delta`: only the factual future is known (BAIR, RoboNet, MetaWorld): cosine
  between predicted and true frame changes.
* :func:`drift_energy`: energy of the change predicted under the zero action relative to
  the energy of true action-induced change.

Each function has a ``*_sums`` twin returning additive sums and counts, so results over
many batches are aggregated exactly (``evaluate_controllability`` does this).

Examples:
    >>> import torch
    >>> from coco_rl.metrics import arc_branch, drift_energy
    >>> branches = torch.rand(5, 3, 3, 8, 8)  # 5 states, 3 actions
    >>> arc_branch(branches, branches, inverse=[1, 0, -1])["arc_ref"]  # a perfect model
    1.0
    >>> current = torch.rand(5, 3, 8, 8)
    >>> drift_energy(current, current[:, None], branches)["de"]  # standing still under zero
    0.0
"""

from __future__ import annotations

from typing import Callable, Iterable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from ..frames import to_float
from .agent import count_agents

__all__ = [
    "arc_branch",
    "arc_branch_sums",
    "arc_branch_correct",
    "arc_delta",
    "arc_delta_sums",
    "drift_energy",
    "drift_energy_sums",
    "arc_delta_from_sums",
    "drift_energy_from_sums",
    "add_sums",
    "evaluate_controllability",
    "PRIVILEGED_KEYS",
]

_EPS_CHANGE = 1e-8  # ||Δgt||² below this: no true change, sample excluded


def _frames(x: torch.Tensor, name: str, ndim: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dims, got shape {tuple(x.shape)}")
    if x.dtype == torch.uint8:
        return x
    if not x.is_floating_point():
        raise ValueError(f"{name} must be uint8 or floating point frames, got {x.dtype}")
    return x


def _to_float(x: torch.Tensor) -> torch.Tensor:
    # float64: sums over ~10^4 pixels keep ties exact enough to be order-independent
    return to_float(x, torch.float64)


def _l1_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``[N, P, D] x [N, Q, D] -> [N, P, Q]`` sums of absolute differences (in [0, 1] units).

    uint8 frames are compared on their integer values in float64, where the sums are
    exact, so ties between branches are real ties whatever the summation order.
    """
    if a.dtype == torch.uint8 and b.dtype == torch.uint8:
        return torch.cdist(a.to(torch.float64), b.to(torch.float64), p=1) / 255.0
    return torch.cdist(_to_float(a), _to_float(b), p=1)


# ------------------------------------------------------------------ branch form
def arc_branch_correct(predictions: torch.Tensor, branches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-state branch-form correctness: ``predictions``, ``branches`` ``[N, B, C, H, W]`` ->
    ``correct [N, B]`` (float64: 1 when the prediction under ``b`` is nearest (MAE) to branch
    ``b`` alone, ``1/n`` when ``n`` branches tie for nearest with ``b`` among them, 0 where
    not ``valid``) and ``valid [N, B]`` (bool: no other true branch equals branch ``b``)."""
    predictions = _frames(predictions, "predictions", 5)
    branches = _frames(branches, "branches", 5)
    if predictions.shape != branches.shape:
        raise ValueError(
            f"predictions {tuple(predictions.shape)} and branches {tuple(branches.shape)} must both be [N, B, C, H, W]"
        )
    n, b = predictions.shape[:2]
    p = predictions.reshape(n, b, -1)
    s = branches.reshape(n, b, -1)
    dist = _l1_distances(p, s)  # (N, B, B): prediction under a vs true branch b
    nearest = dist == dist.amin(-1, keepdim=True)  # (N, B, B): every branch tied for nearest
    # a tie among n nearest branches earns 1/n: breaking it by index would credit an
    # undecided prediction (e.g. the copy predictor) with the lowest-index action
    correct = nearest.diagonal(dim1=-2, dim2=-1).to(torch.float64) / nearest.sum(-1)
    eye = torch.eye(b, dtype=torch.bool, device=predictions.device)
    same = _l1_distances(s, s) == 0  # (N, B, B): identical true branches
    valid = ~(same & ~eye).any(-1)
    return correct * valid, valid


def arc_branch_sums(
    predictions: torch.Tensor, branches: torch.Tensor, inverse: Sequence[int] | torch.Tensor
) -> dict[str, torch.Tensor]:
    """Per-action sums behind :func:`arc_branch`: ``correct [B]`` (float64: a tie among
    ``n`` nearest branches counts ``1/n``), ``valid [B]`` (non-ambiguous states) and
    ``excluded [B]``, all on the device of ``predictions``."""
    correct, valid = arc_branch_correct(predictions, branches)
    return _branch_sums(correct, valid, inverse)


def _branch_sums(correct: torch.Tensor, valid: torch.Tensor, inverse: Sequence[int] | torch.Tensor) -> dict:
    """:func:`arc_branch_sums` from the per-state ``correct``, ``valid`` ``[N, B]``."""
    b = correct.shape[1]
    inverse = torch.as_tensor(inverse, dtype=torch.long, device=correct.device)
    if inverse.shape != (b,) or ((inverse < -1) | (inverse >= b)).any():
        raise ValueError(f"inverse must hold {b} entries in [-1, {b}), got {inverse.tolist()}")
    return {"correct": correct.sum(0), "valid": valid.sum(0), "excluded": (~valid).sum(0), "inverse": inverse}


def _arc_branch_from_sums(sums: Mapping[str, torch.Tensor], names: Sequence[str] | None = None) -> dict:
    correct, valid, inverse = sums["correct"].double(), sums["valid"].double(), sums["inverse"]
    b = len(correct)
    names = list(names) if names is not None else [str(i) for i in range(b)]
    has_inv = inverse >= 0
    inv_idx = inverse[has_inv]
    n_inv = valid[inv_idx].sum()
    per_action = {names[i]: float(correct[i] / valid[i]) if valid[i] > 0 else float("nan") for i in range(b)}
    return {
        "arc_ref": float(correct.sum() / valid.sum()) if valid.sum() > 0 else float("nan"),
        "arc_inv": float(correct[inv_idx].sum() / n_inv) if n_inv > 0 else float("nan"),
        "arc_per_action": per_action,
        "n_ref": int(valid.sum()),
        "n_inv": int(n_inv),
        "n_excluded_ref": int(sums["excluded"].sum()),
        "n_excluded_inv": int(sums["excluded"][inv_idx].sum()),
    }


def arc_branch(
    predictions: torch.Tensor,
    branches: torch.Tensor,
    inverse: Sequence[int] | torch.Tensor,
    names: Sequence[str] | None = None,
) -> dict:
    """Branch-form ARC.

    Args:
        predictions: ``[N, B, C, H, W]``; ``predictions[n, b]`` is the prediction under action ``b``.
        branches: ``[N, B, C, H, W]``; ``branches[n, b]`` is the true next frame under ``b``.
        inverse: ``[B]``; ``inverse[b]`` is the index of ``b``'s inverse, or -1.
        names: optional action names for the per-action figures.

    Returns:
        ``arc_ref`` (mean correctness over states and actions; a prediction tied between
        ``n`` nearest branches, one of them right, counts ``1/n``), ``arc_inv`` (correctness of
        the prediction under ``I(a)`` against branch ``I(a)``, over actions with an inverse),
        ``arc_per_action``, and the counts ``n_ref``, ``n_inv``, ``n_excluded_ref``,
        ``n_excluded_inv`` (state-action pairs left out because two true branches coincide).
    """
    return _arc_branch_from_sums(arc_branch_sums(predictions, branches, inverse), names)


# ------------------------------------------------------------------- delta form
def _deltas(current, frames, name):
    frames = _frames(frames, name, 5)
    if frames.shape[0] != current.shape[0] or frames.shape[2:] != current.shape[1:]:
        raise ValueError(f"{name} {tuple(frames.shape)} does not match current {tuple(current.shape)} as [N, K, C, H, W]")
    return (_to_float(frames) - _to_float(current)[:, None]).flatten(2)  # (N, K, D)


def arc_delta_sums(current, target, pred_ref, pred_inv, inv_valid: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Sums behind :func:`arc_delta`; ``inv_valid [N, K]`` (default: all True) marks the
    ``(sample, k)`` pairs whose inverse rollout is defined."""
    current = _frames(current, "current", 4)
    d_gt = _deltas(current, target, "target")
    d_ref = _deltas(current, pred_ref, "pred_ref")
    d_inv = _deltas(current, pred_inv, "pred_inv")
    if not d_gt.shape == d_ref.shape == d_inv.shape:
        raise ValueError(f"target, pred_ref, pred_inv must share [N, K, ...]: {d_gt.shape}, {d_ref.shape}, {d_inv.shape}")
    energy = d_gt.pow(2).sum(-1)  # (N, K)
    valid = energy >= _EPS_CHANGE
    if inv_valid is None:
        inv_valid = torch.ones_like(valid)
    elif tuple(inv_valid.shape) != tuple(valid.shape) or inv_valid.dtype != torch.bool:
        raise ValueError(f"inv_valid must be bool {tuple(valid.shape)} ([N, K]), got {inv_valid.dtype} {tuple(inv_valid.shape)}")
    inv_valid = inv_valid.to(valid.device)
    gt_norm = energy.sqrt()

    def cos(x):
        # a predicted change of zero has no direction: cosine 0
        return (x * d_gt).sum(-1) / (x.norm(dim=-1) * gt_norm).clamp_min(1e-12)

    inv_used = valid & inv_valid
    return {
        "cos_ref": cos(d_ref)[valid].sum(),
        "cos_inv": cos(-d_inv)[inv_used].sum(),
        "n": valid.sum(),
        "n_inv": inv_used.sum(),
        "excluded": (~valid).sum(),
        "inv_undefined": (~inv_valid).sum(),
    }


def arc_delta(current, target, pred_ref, pred_inv, inv_valid: torch.Tensor | None = None) -> dict:
    """Delta-form ARC.

    Args:
        current: ``[N, C, H, W]`` the last context frame ``s_t``.
        target: ``[N, K, C, H, W]`` true future frames ``s_{t+1..t+K}``.
        pred_ref: ``[N, K, C, H, W]`` predictions under the reference actions.
        pred_inv: ``[N, K, C, H, W]`` predictions under the per-step inverse actions
            ``I(a_t), .., I(a_{t+k-1})``.
        inv_valid: optional bool ``[N, K]``; False where some ``I(a_{t+j})``, ``j < k``, is
            undefined, so ``pred_inv[:, k]`` is no inverse rollout and is left out of ``arc_inv``.

    Returns:
        ``arc_ref = mean cos(Δref, Δgt)``, ``arc_inv = mean cos(-Δinv, Δgt)`` over
        (sample, k) with a true change (and, for ``arc_inv``, a defined inverse), ``n`` and
        ``n_inv`` used, ``n_excluded`` (``‖Δgt‖² < 1e-8``) and ``n_inv_undefined``.

    Examples:
        >>> import torch
        >>> s = torch.zeros(1, 1, 1, 2)
        >>> gt = torch.tensor([[1.0, 0.0]]).view(1, 1, 1, 1, 2)
        >>> out = arc_delta(s, gt, pred_ref=torch.tensor([[1.0, 1.0]]).view(1, 1, 1, 1, 2), pred_inv=-gt)
        >>> round(out["arc_ref"], 4), out["arc_inv"]  # cos 45 deg; the inverse undoes the change
        (0.7071, 1.0)
    """
    return arc_delta_from_sums(arc_delta_sums(current, target, pred_ref, pred_inv, inv_valid))


def arc_delta_from_sums(s: Mapping[str, torch.Tensor]) -> dict:
    """:func:`arc_delta` from (accumulated) :func:`arc_delta_sums`."""
    n, n_inv = int(s["n"]), int(s["n_inv"])
    return {
        "arc_ref": float(s["cos_ref"] / n) if n else float("nan"),
        "arc_inv": float(s["cos_inv"] / n_inv) if n_inv else float("nan"),
        "n": n,
        "n_inv": n_inv,
        "n_excluded": int(s["excluded"]),
        "n_inv_undefined": int(s["inv_undefined"]),
    }


# ----------------------------------------------------------------- drift energy
def _squared_energy(current: torch.Tensor, frames: torch.Tensor, name: str) -> tuple[torch.Tensor, int]:
    """Sum over (sample, k) of ``‖frame − s_t‖²`` and the number of (sample, k) pairs."""
    frames = _frames(frames, name, 5)
    if frames.shape[0] != current.shape[0] or frames.shape[2:] != current.shape[1:]:
        raise ValueError(f"{name} {tuple(frames.shape)} does not match current {tuple(current.shape)} as [N, K, C, H, W]")
    if frames.dtype == torch.uint8 and current.dtype == torch.uint8:
        # exact integer arithmetic, then rescale: cheaper than float64 and exact
        d = frames.to(torch.int32) - current.to(torch.int32)[:, None]
        energy = (d * d).sum(dtype=torch.int64).to(torch.float64) / 255.0**2
    else:
        d = _to_float(frames) - _to_float(current)[:, None]
        energy = d.pow(2).sum()
    return energy, frames.shape[0] * frames.shape[1]


def drift_energy_sums(current, pred_zero, target) -> dict[str, torch.Tensor]:
    current = _frames(current, "current", 4)
    e_zero, n_zero = _squared_energy(current, pred_zero, "pred_zero")
    e_true, n_true = _squared_energy(current, target, "target")
    pixels = current[0].numel() if current.shape[0] else 1
    return {
        "energy_zero": e_zero,
        "n_zero": torch.tensor(n_zero, device=current.device),
        "mse_zero": e_zero / pixels,  # sum over samples of the per-pixel mean
        "energy_true": e_true,
        "n_true": torch.tensor(n_true, device=current.device),
    }


def drift_energy_from_sums(s: Mapping[str, torch.Tensor]) -> dict:
    """:func:`drift_energy` from (accumulated) :func:`drift_energy_sums`."""
    e_zero = float(s["energy_zero"] / s["n_zero"])
    e_true = float(s["energy_true"] / s["n_true"])
    return {
        "de": e_zero / e_true if e_true > 0 else float("nan"),
        "de_mse": float(s["mse_zero"] / s["n_zero"]),
        "energy_zero": e_zero,
        "energy_true": e_true,
    }


def drift_energy(current, pred_zero, target) -> dict:
    """Drift energy.

    Args:
        current: ``[N, C, H, W]`` the last context frame ``s_t``.
        pred_zero: ``[N, K, C, H, W]`` predictions under the zero action.
        target: ``[N, J, C, H, W]`` true frames ``s'_j`` whose change from ``s_t`` is the
            reference energy: future frames (delta form) or the branch frames (branch form).

    Returns:
        ``de = mean ‖ŝ⁰ − s_t‖² / mean ‖s'_j − s_t‖²`` (0: still; 1: moves like a real
        action; NaN when the targets never change), ``de_mse`` (mean squared pixel drift),
        and both energies.
    """
    return drift_energy_from_sums(drift_energy_sums(current, pred_zero, target))


# ------------------------------------------------------------- whole-dataset run
def add_sums(acc: dict, new: dict) -> dict:
    """Accumulate the ``*_sums`` of one batch into ``acc`` (in place; ``inverse`` is kept, not summed)."""
    for k, v in new.items():
        acc[k] = v if k not in acc or k == "inverse" else acc[k] + v
    return acc


Predictor = Callable[[TensorDictBase, torch.Tensor], torch.Tensor]

PRIVILEGED_KEYS = ("next", "state", "blocked")
"""Batch entries that hold the factual outcome or the simulator's state: only a predictor
marked ``privileged = True`` (the references in :mod:`coco_rl.evaluation.references`) sees them."""


def evaluate_controllability(
    predict: Predictor,
    dataset,
    *,
    context_frames: int = 1,
    batch_size: int = 256,
    groups: Mapping[str, Iterable[str]] | None = None,
    indices: Sequence[int] | torch.Tensor | None = None,
    progress: bool = True,
) -> dict:
    """Run a predictor over a Mini-SSMB split's branches and return the controllability table.

    Args:
        predict: ``predict(context, actions) -> frames``. ``context`` is the batch of test
            states (a TensorDict ``[n]`` with ``pixels``, ``("context", "pixels")``
            ``[n, context_frames, 3, H, W]`` and the factual ``action``; never the branch
            frames). Only a predictor with the attribute ``privileged = True`` (the
            reference predictors) also gets :data:`PRIVILEGED_KEYS`: the factual ``next``
            entries, the simulator ``state`` and ``blocked``. ``actions`` is one-hot
            ``[n, 1, n_actions]``. Returns ``[n, 1, 3, H, W]`` or ``[n, 3, H, W]`` frames,
            uint8 or float in [0, 1].
        dataset: a :class:`~coco_rl.data.MiniSSMB` split (its ``algebra`` gives the
            evaluated actions, their inverses and the zero action).
        context_frames: history length handed to the predictor.
        batch_size: states per predictor call.
        groups: named subsets of actions for restricted ARC (default: ``motion`` =
            forward, ``rotation`` = left/right).
        indices: evaluate only these test states (default: all of them).
        progress: show a tqdm bar.

    Returns:
        ``ARC_ref``, ``ARC_inv``, ``ARC_<group>`` (``ARC_motion``, ``ARC_rotation``), ``DE``,
        ``DE_mse``, ``ARC_per_action``; the forward split ``ARC_forward_free`` and
        ``ARC_forward_blocked`` (``ARC`` of the forward predictions on the states whose cell
        ahead is free, resp. blocked, by the split's ``blocked`` entry, which the predictor
        does not see); ``agent_kept_per_action`` (the fraction of predicted frames holding
        exactly one agent, :func:`~coco_rl.metrics.agent.count_agents`, under each evaluated
        action and the zero action) and ``agent_kept_min``, its lowest value; and the counts
        (``n_forward_free``, ``n_forward_blocked`` among them).
    """
    algebra = dataset.algebra
    evaluated = list(algebra.evaluated)
    names = [algebra.names[i] for i in evaluated]
    inverse = [evaluated.index(algebra.inverse[e]) if algebra.inverse[e] in evaluated else -1 for e in evaluated]
    groups = dict(groups) if groups is not None else {"motion": ("forward",), "rotation": ("left", "right")}
    arc_acc, de_acc, split_acc, kept_acc = {}, {}, {}, {}
    n_states = 0
    batches, total = _branch_batches(dataset, batch_size, context_frames, indices)
    # a model must not see the outcome it is scored on: the factual next frame is one of the branches
    hidden = ("branches",) if getattr(predict, "privileged", False) else ("branches", *PRIVILEGED_KEYS)
    for batch in tqdm(batches, total=total, desc="controllability", disable=not progress):
        n = batch.batch_size[0]
        preds = _predict_each_action(predict, batch.exclude(*hidden), (n, 1, *batch["pixels"].shape[1:]), algebra)
        current = batch["pixels"]
        branches = batch["branches", "pixels"][:, evaluated]
        correct, valid = arc_branch_correct(torch.stack([preds[a] for a in evaluated], 1), branches)
        add_sums(arc_acc, _branch_sums(correct, valid, inverse))
        add_sums(de_acc, drift_energy_sums(current, preds[algebra.zero][:, None], branches))
        add_sums(split_acc, _forward_split_sums(correct, valid, batch["blocked"], names.index("forward")))
        add_sums(kept_acc, {algebra.names[a]: (count_agents(p) == 1).sum() for a, p in preds.items()})
        n_states += n
    table = _controllability_table(arc_acc, de_acc, names, groups, n_states)
    table.update(_forward_split_table(split_acc))
    per_action = {name: float(kept) / n_states if n_states else float("nan") for name, kept in kept_acc.items()}
    table.update(agent_kept_per_action=per_action, agent_kept_min=min(per_action.values(), default=float("nan")))
    return table


def _forward_split_sums(correct: torch.Tensor, valid: torch.Tensor, blocked: torch.Tensor, forward: int) -> dict:
    """The forward predictions' summed correctness and counts ``valid`` on the free and the
    blocked states (``correct``, ``valid`` ``[N, B]``, ``blocked [N]`` bool)."""
    blocked = blocked.to(torch.bool).reshape(-1).to(correct.device)
    if blocked.shape[0] != correct.shape[0]:
        raise ValueError(f"blocked {tuple(blocked.shape)} must hold one entry per state ({correct.shape[0]})")
    c, v = correct[:, forward], valid[:, forward]
    return {"free": c[~blocked].sum(), "n_free": v[~blocked].sum(),
            "blocked": c[blocked].sum(), "n_blocked": v[blocked].sum()}


def _forward_split_table(acc: dict) -> dict:
    def ratio(k):
        return float(acc[k] / acc[f"n_{k}"]) if acc[f"n_{k}"] > 0 else float("nan")

    return {"ARC_forward_free": ratio("free"), "ARC_forward_blocked": ratio("blocked"),
            "n_forward_free": int(acc["n_free"]), "n_forward_blocked": int(acc["n_blocked"])}


def _branch_batches(dataset, batch_size: int, context_frames: int, indices) -> tuple[Iterable, int]:
    """The split's branch batches (of ``indices``, or of every state) and how many there are."""
    if indices is None:
        return dataset.branch_batches(batch_size, context_frames), -(-len(dataset) // batch_size)
    chunks = torch.as_tensor(indices, dtype=torch.long).split(batch_size)
    return (dataset.branch_batch(chunk, context_frames) for chunk in chunks), len(chunks)


def _predict_each_action(predict: Predictor, context, expected: tuple, algebra) -> dict[int, torch.Tensor]:
    """The predicted next frame ``[n, 3, H, W]`` of every state under each evaluated action
    and the zero action (one-hot ``[n, 1, A]``), keyed by action index; a prediction of
    another shape than ``expected`` (``[n, 1, 3, H, W]``, the step axis optional) is an error."""
    preds = {}
    for a in [*algebra.evaluated, algebra.zero]:
        onehot = torch.zeros(expected[0], 1, algebra.n, dtype=torch.long)
        onehot[..., a] = 1
        out = predict(context, onehot)
        if out.ndim == 4:
            out = out[:, None]
        if tuple(out.shape) != expected:
            raise ValueError(f"predictor returned shape {tuple(out.shape)} for action {algebra.names[a]}, expected {expected}")
        preds[a] = out[:, 0]
    return preds


def _controllability_table(arc_acc: dict, de_acc: dict, names: list[str], groups: dict, n_states: int) -> dict:
    """ARC (overall, per group, per action) and DE from the summed counts."""
    arc = _arc_branch_from_sums(arc_acc, names)
    de = drift_energy_from_sums(de_acc)
    table = {"ARC_ref": arc["arc_ref"], "ARC_inv": arc["arc_inv"]}
    for group, members in groups.items():
        idx = [names.index(m) for m in members]
        valid = arc_acc["valid"][idx].sum()
        table[f"ARC_{group}"] = float(arc_acc["correct"][idx].sum().double() / valid) if valid > 0 else float("nan")
    table.update(
        DE=de["de"],
        DE_mse=de["de_mse"],
        ARC_per_action=arc["arc_per_action"],
        n_states=n_states,
        n_excluded_ref=arc["n_excluded_ref"],
        n_excluded_inv=arc["n_excluded_inv"],
    )
    return table

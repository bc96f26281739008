"""The CoCo objectives (paper §3.2-3.3) as TorchRL ``LossModule``s.

All terms are token cross-entropies (DESIGN: distances on discrete tokens are
differentiable cross-entropies; pixel distances are for metrics). On a ``[B, T]`` clip
with ``C`` context frames the window is: context ``Z_{<=t}`` (the first ``C`` frames,
``t = C - 1``), actions ``A = a_t..a_{t+K-1}``, future ``Z_{t+1..t+K}``.

* reference (``PredictionLoss``, every objective): teacher-forced K-step cross-entropy
  ``L_ref`` plus reward (MSE) and termination (BCE) heads.
* MSC2 (``MSC2Loss``):
  - cycle: a greedy K-step reference rollout under stop-gradient (KV-cached generation)
    whose endpoint is decoded and re-tokenized; from there the reversed inverse actions
    ``I(A)`` are teacher-forced back in time and trained toward ``Z_t`` (the paper's
    ``d(S~_t, S_t)``, ``cycle_target="start"``) or toward every frame
    ``Z_{t+K-1}, ..., Z_t`` (``cycle_target="all"``). The inverse rollout's context holds
    only frames *after* the latest cycle target (see ``CoCoLoss``), so no target can be
    copied from it. Sequences holding an action without an inverse are masked out (the
    algebra's validity mask); they are not even rolled out.
  - zero: the zero action ``K`` times, trained toward ``Z_t`` at every step.
  ``L_MSC2 = lambda_ref L_ref + lambda_cyc L_cyc + lambda_zero L_zero``.
* ASC2 (``ASC2Loss``): the mirrored branch (width-flipped context and future, mirrored
  actions) is teacher-forced beside the original and
  ``L_mir = SmoothL1(flip_w(H_fut), H~_fut)`` on the hidden states reshaped to the
  ``h x w`` grid. ``L_ASC2 = L_CE + lambda_mir L_mir``.
* decoded pixels (any objective, ``lambda_pix > 0``): the reference branch's expected FSQ
  code per slot, ``E_softmax[q]``, decoded by the (frozen) tokenizer and compared in MSE
  with the decoded target ``D(Z_{t+1..t+K})``. Cross-entropy scores a code one FSQ level
  from the target like any other wrong code; this term scores it by how far its frame is,
  so near misses pull the distribution toward the target's neighbourhood.
* ``CoCoLoss``: both, with every teacher-forced branch (reference, zero, inverse,
  mirrored) in one batched forward pass.
* a model with an intra-frame refiner (``model.transformer.refine_layers > 0``,
  :mod:`coco_rl.models.refine`): every branch's cross-entropy is the trunk's plus the
  refiner's on the slots it had masked (``refined_logits``, ``refine_mask``: its prediction
  of the branch's target with a random share of the slots masked), so the counterfactual
  branches train the frames a user sees too; ``ce_refined`` reports the reference branch's.

Outputs: a TensorDict whose ``loss_*`` entries sum to the training loss (the
counterfactual ramp ``cf_warmup`` is already applied to ``loss_zero``, ``loss_cyc`` and
``loss_mir``); the other entries (``ce_*``, ``token_acc_ref``, ``cycle_valid_fraction``,
``cf_weight``) are diagnostics.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
    >>> from coco_rl.objectives import CoCoLoss
    >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2))
    >>> px = torch.randint(0, 256, (4, 3, 3, 64, 64), dtype=torch.uint8)
    >>> clip = TensorDict(
    ...     pixels=px[:, :2], action=torch.nn.functional.one_hot(torch.randint(0, 4, (4, 2)), 4),
    ...     next=TensorDict(pixels=px[:, 1:], reward=torch.zeros(4, 2, 1),
    ...                     terminated=torch.zeros(4, 2, 1, dtype=torch.bool), batch_size=[4, 2]),
    ...     batch_size=[4, 2])
    >>> loss = CoCoLoss(model, horizon=2)
    >>> out = loss(clip)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_cyc', 'loss_mir', 'loss_ref', 'loss_reward', 'loss_termination', 'loss_zero']
    >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from ..actions import inverse_sequence
from ..frames import to_uint8
from ..models.world_model import CoCoWorldModel
from ..transforms import flip_width
from .config import LossConfig

__all__ = ["PredictionLoss", "MSC2Loss", "ASC2Loss", "CoCoLoss"]


def _ce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean token cross-entropy per sequence: logits ``[B, K, N, V]``, target ``[B, K, N]`` -> ``[B]``;
    with ``mask [B, K, N]``, the mean over the masked slots only."""
    ce = F.cross_entropy(logits.flatten(0, 2).float(), target.flatten(), reduction="none").view(target.shape)
    if mask is None:
        return ce.mean((1, 2))
    m = mask.to(ce.dtype)
    return (ce * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1.0)


def _branch_ce(part: TensorDictBase, target: torch.Tensor, steps: slice = slice(None)) -> torch.Tensor:
    """A branch's token cross-entropy per sequence ``[B]`` on its future ``steps``: the trunk's
    ``logits`` plus, for a model with a refiner, its ``refined_logits`` on the slots it had
    masked (both predict the same tokens, so both are trained toward the branch's target)."""
    ce = _ce(part["logits"][:, steps], target[:, steps])
    refined = part.get("refined_logits", None)
    if refined is None:
        return ce
    return ce + _ce(refined[:, steps], target[:, steps], part["refine_mask"][:, steps])


class CoCoLoss(LossModule):
    """Reference prediction + MSC2 + ASC2 in one batched teacher-forced pass.

    Args:
        world_model: the :class:`~coco_rl.models.CoCoWorldModel` to train.
        horizon: ``K``, future steps per window (the clip needs ``T >= C - 1 + K``).
        config: the weights and options (:class:`~coco_rl.objectives.LossConfig`, whose
            defaults are the paper's; its ``kind`` is this class's). ``options``
            override single fields (``cf_warmup=4``). The weights this class's kind leaves
            out are 0 (:meth:`LossConfig.effective`).

    The options (``LossConfig``): ``lambda_ref``, ``lambda_cyc``, ``lambda_zero`` weigh the
    reference and MSC2 branches (0 disables a branch); ``lambda_mir`` the ASC2 mirror term;
    ``lambda_reward``, ``lambda_termination`` the heads; ``lambda_pix`` the decoded-pixel
    term on the reference branch. ``cycle_target``: ``"start"`` (the paper's ``d(S~_t, S_t)``)
    trains the inverse rollout toward ``Z_t`` only, ``"all"`` toward every reversed frame
    ``Z_{t+K-1}, ..., Z_t``. ``cycle_context``: where the inverse rollout starts,
    ``"rollout"`` (the paper: the model's own greedy reference rollout, its endpoint
    re-tokenized) or ``"true"`` (the true frames: the cycle term supervises the inverse
    actions with real transitions even while the model's own rollout is wrong).
    ``cf_fraction``: the share of the batch that also gets the counterfactual branches (zero,
    inverse, mirror); the reference loss always uses the whole batch. Replay batches are
    random, so the first ``ceil(cf_fraction * B)`` clips are a random subset. ``cf_warmup``:
    ``N > 0`` weights ``loss_zero``, ``loss_cyc`` and ``loss_mir`` by ``min(1, (step + 1) / N)``,
    the step being the last one given to :meth:`set_step` (0 until then); 0 disables the ramp.

    The inverse rollout's context. It ends at the rollout's endpoint ``t + K`` and holds only
    frames later than the latest cycle target, because a target frame (or the model's own
    prediction of it) in the context lets the term be met by copying instead of by the
    inverse actions: with ``C = 2, K = 1`` a context ``[Z_t, Z^_{t+1}]`` contains the
    target ``Z_t`` itself. So the context is ``Z^_{t+K-C'+1..t+K}`` with
    ``C' = min(C, K)`` for ``"start"`` (every frame after ``t`` may serve) and ``C' = 1``
    (the endpoint alone, as in the paper's ``f(S^_{t+K}, I(A))``) for ``"all"``. A context
    shorter than ``C`` is not padded (padding would invent a history): the transformer
    takes any context length, and such an inverse branch runs in a forward pass of its own
    beside the batched one.

    Examples:
        >>> import torch
        >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
        >>> loss = CoCoLoss(CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1)), cf_warmup=4)
        >>> [loss.set_step(s) for s in (0, 1, 3, 10)]
        [0.25, 0.5, 1.0, 1.0]
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``set_keys``).

        Attributes:
            pixels, next_pixels: frames at ``t`` and ``t+1`` (uint8).
            tokens, next_tokens: precomputed tokens of those frames (optional, saves encoding).
            mirror_tokens, next_mirror_tokens: precomputed tokens of the width-flipped frames.
            action: the actions.
            reward, terminated: targets of the reward and termination heads.
        """

        pixels: NestedKey = "pixels"
        next_pixels: NestedKey = ("next", "pixels")
        tokens: NestedKey = "tokens"
        next_tokens: NestedKey = ("next", "tokens")
        mirror_tokens: NestedKey = "mirror_tokens"
        next_mirror_tokens: NestedKey = ("next", "mirror_tokens")
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    kind = "coco"
    """The :data:`~coco_rl.objectives.LOSS_KINDS` entry this class runs."""

    def __init__(self, world_model: CoCoWorldModel, horizon: int = 1, config: LossConfig | None = None, **options):
        super().__init__()
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        unknown = set(options) - {f.name for f in dataclasses.fields(LossConfig)} - {"kind"}
        if unknown or "kind" in options:
            raise TypeError(f"{type(self).__name__}: unknown options {sorted(unknown | ({'kind'} & set(options)))}; "
                            f"options are LossConfig's fields but kind")
        cfg = dataclasses.replace(config if config is not None else LossConfig(kind=self.kind), kind=self.kind, **options)
        self.config = cfg.effective()
        self.world_model = world_model
        self.horizon = horizon
        self.lambda_ref = self.config.lambda_ref
        self.lambda_cyc = self.config.lambda_cyc
        self.lambda_zero = self.config.lambda_zero
        self.lambda_mir = self.config.lambda_mir
        self.lambda_reward = self.config.lambda_reward
        self.lambda_termination = self.config.lambda_termination
        self.lambda_pix = self.config.lambda_pix
        self.cf_fraction = self.config.cf_fraction
        self.cf_warmup = self.config.cf_warmup
        self.cycle_context = self.config.cycle_context
        self.cycle_target = self.config.cycle_target
        self.cf_weight = self.set_step(0)

    def set_step(self, step: int) -> float:
        """Set the optimisation step about to run; returns the counterfactual weight
        ``min(1, (step + 1) / cf_warmup)`` (1 without a ramp) that the next calls apply."""
        self.cf_weight = min(1.0, (step + 1) / self.cf_warmup) if self.cf_warmup > 0 else 1.0
        return self.cf_weight

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def uses_mirror(self) -> bool:
        return self.lambda_mir > 0

    # ------------------------------------------------------------------ inputs
    def _get(self, td: TensorDictBase, key: NestedKey, default=KeyError):
        value = td.get(key, None)
        if value is None:
            if default is KeyError:
                raise KeyError(f"{type(self).__name__}: batch has no {key!r}; keys: {sorted(map(str, td.keys(True, True)))}")
            return default
        return value

    def _frames(self, td: TensorDictBase, tok_key, next_key, px_key, next_px_key, mirrored: bool) -> torch.Tensor:
        """Tokens of all ``T + 1`` frames ``[B, T+1, N]``, from the batch or by encoding."""
        tok, nxt = self._get(td, tok_key, None), self._get(td, next_key, None)
        if tok is None or nxt is None:
            px = self._get(td, px_key)
            last = self._get(td, next_px_key)[:, -1:]
            frames = torch.cat([px, last], 1)
            if mirrored:
                frames = flip_width(frames)
            return self.world_model.encode(frames)
        return torch.cat([tok, nxt[:, -1:]], 1).to(self.world_model.device)

    def _window(self, td: TensorDictBase):
        if td.batch_dims != 2:
            raise ValueError(f"{type(self).__name__} expects a [B, T] clip, got batch_size {tuple(td.batch_size)}")
        k = self.tensor_keys
        c, K = self.world_model.config.context_frames, self.horizon
        t = td.batch_size[1]
        if t < c - 1 + K:
            raise ValueError(f"clip of {t} steps is too short for {c} context frames and horizon {K} (needs {c - 1 + K})")
        frames = self._frames(td, k.tokens, k.next_tokens, k.pixels, k.next_pixels, mirrored=False)
        actions = self._get(td, k.action).to(self.world_model.device)
        self.world_model.check_actions(actions)
        return frames, actions, c, K

    # ----------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        model = self.world_model
        alg = model.algebra
        frames, actions, c, K = self._window(tensordict)
        b = frames.shape[0]
        ctx, fut, act = frames[:, :c], frames[:, c : c + K], actions[:, c - 1 : c - 1 + K]
        current = frames[:, c - 1 : c]  # Z_t, (B, 1, N)
        m = min(b, max(1, math.ceil(self.cf_fraction * b)))  # clips with counterfactual branches

        # every teacher-forced branch: (context, actions, future tokens, targets)
        branches = {"ref": (ctx, act, fut)}
        if self.lambda_zero > 0:
            branches["zero"] = (ctx[:m], alg.zero_action(act[:m]), current[:m].expand(-1, K, -1))
        valid = None
        if self.lambda_cyc > 0:
            inv_act, step_valid = inverse_sequence(act[:m], alg)  # reversed per-step inverses
            valid = step_valid.all(-1)  # (m,)
            if valid.any():
                branches["inv"] = self._inverse_branch(ctx[:m], act[:m], frames[:m], inv_act, valid, c, K)
        if self.uses_mirror:
            sub = tensordict[:m] if m < b else tensordict
            mframes = self._frames(sub, k.mirror_tokens, k.next_mirror_tokens, k.pixels, k.next_pixels, mirrored=True)
            branches["mir"] = (mframes[:, :c], alg.mirror_action(act[:m]), mframes[:, c : c + K])

        parts = {}
        # one teacher-forced pass per context length: all branches but a short inverse context
        for length in sorted({br[0].shape[1] for br in branches.values()}, reverse=True):
            group = [name for name, br in branches.items() if br[0].shape[1] == length]
            out = model.predict(
                torch.cat([branches[n][0] for n in group]),
                torch.cat([branches[n][1].to(act.dtype) for n in group]),
                torch.cat([branches[n][2] for n in group]),
            )
            parts.update(zip(group, out.split([branches[n][0].shape[0] for n in group])))
        return self._losses(tensordict, parts, branches, fut, current, valid, b, K)

    @torch.no_grad()
    def _inverse_branch(self, ctx, act, frames, inv_act, valid, c, K):
        """Context, actions and teacher-forced frames of the inverse rollout for the
        invertible sequences (the context rule is in the class docstring)."""
        model = self.world_model
        idx = valid.nonzero().squeeze(-1)
        n_ctx = min(c, K) if self.cycle_target == "start" else 1
        if self.cycle_context == "true":
            after = frames[idx, c : c + K]  # Z_{t+1..t+K}
        else:
            ref = model.transformer.generate(ctx[idx], act[idx])["tokens"]  # greedy, KV cache, no grad
            # the endpoint is decoded and tokenized again, as a real frame would be
            end = model.encode(to_uint8(model.decode(ref[:, -1])))
            after = torch.cat([ref[:, :-1], end[:, None]], 1)  # Z^_{t+1..t+K}
        inv_ctx = after[:, K - n_ctx :]
        target = frames[idx, c - 1 : c - 1 + K].flip(1)  # Z_{t+K-1}, ..., Z_t
        return inv_ctx, inv_act[idx], target

    def _pixel_error(self, logits: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
        """MSE between the decoded expected codes of ``logits [B, K, N, V]`` and the decoded
        target tokens ``fut [B, K, N]`` (frames on the [0, 1] scale); gradients reach the logits only."""
        tok = self.world_model.tokenizer
        table = tok.fsq.indices_to_codes(torch.arange(logits.shape[-1], device=logits.device))  # (V, d)
        q = logits.float().softmax(-1) @ table  # (B, K, N, d), on the FSQ scale
        with torch.no_grad():  # unclamped like the prediction: the target's own codes score 0
            target = tok.decode_latents(tok.fsq.indices_to_codes(fut))  # (B, K, 3, H, W)
        return F.mse_loss(tok.decode_latents(q).float(), target.float())

    def _losses(self, td, parts, branches, fut, current, valid, b, K) -> TensorDict:
        k = self.tensor_keys
        ref = parts["ref"]
        ce_ref = _branch_ce(ref, fut)
        out = {"loss_ref": self.lambda_ref * ce_ref.mean(), "ce_ref": ce_ref.mean().detach()}
        out["token_acc_ref"] = (ref["logits"].argmax(-1) == fut).float().mean().detach()
        if "refined_logits" in ref.keys():
            out["ce_refined"] = _ce(ref["refined_logits"], fut, ref["refine_mask"]).mean().detach()
        if self.lambda_pix > 0:
            mse = self._pixel_error(ref["logits"], fut)
            out["loss_pix"] = self.lambda_pix * mse
            out["pix_mse"] = mse.detach()
        c = self.world_model.config.context_frames
        reward = self._get(td, k.reward, None)
        if reward is not None and self.lambda_reward > 0:
            target = reward[:, c - 1 : c - 1 + K].to(ref["reward"])
            out["loss_reward"] = self.lambda_reward * F.mse_loss(ref["reward"], target)
        term = self._get(td, k.terminated, None)
        if term is not None and self.lambda_termination > 0:
            target = term[:, c - 1 : c - 1 + K].to(ref["termination_logit"])
            out["loss_termination"] = self.lambda_termination * F.binary_cross_entropy_with_logits(ref["termination_logit"], target)
        if "zero" in branches:
            ce_zero = _branch_ce(parts["zero"], branches["zero"][2]).mean()
            out["loss_zero"] = self.cf_weight * self.lambda_zero * ce_zero
            out["ce_zero"] = ce_zero.detach()
        if self.lambda_cyc > 0:
            out["cycle_valid_fraction"] = valid.float().mean()
            if "inv" in parts:
                # the last inverse step predicts Z_t under "start"; the mean is over the
                # invertible sequences only (the others are masked out)
                steps = slice(-1, None) if self.cycle_target == "start" else slice(None)
                ce_cyc = _branch_ce(parts["inv"], branches["inv"][2], steps).mean()
                out["ce_cyc"] = ce_cyc.detach()
            else:
                ce_cyc = ref["logits"].sum() * 0.0  # keeps the graph connected
                out["ce_cyc"] = ce_cyc.detach()
            out["loss_cyc"] = self.cf_weight * self.lambda_cyc * ce_cyc
        if "mir" in branches:
            h = ref["hidden"][: parts["mir"]["hidden"].shape[0]]  # (m, K, N, D)
            g = self.world_model.config.tokenizer.grid
            h_grid = h.reshape(*h.shape[:2], g, g, h.shape[-1])
            flipped = h_grid.flip(3).reshape(h.shape)  # F_w: reverse the width axis of the grid
            l_mir = F.smooth_l1_loss(flipped, parts["mir"]["hidden"])
            out["loss_mir"] = self.cf_weight * self.lambda_mir * l_mir
            out["mirror_l1"] = l_mir.detach()
        if any(key in out for key in ("loss_zero", "loss_cyc", "loss_mir")):
            out["cf_weight"] = torch.tensor(self.cf_weight, device=ref["logits"].device)
        return TensorDict(out, batch_size=[])


class PredictionLoss(CoCoLoss):
    """The baseline: teacher-forced K-step token cross-entropy plus reward and termination
    heads (no counterfactual branch)."""

    kind = "baseline"


class MSC2Loss(CoCoLoss):
    """Multi-step counterfactual consistency: reference + cycle + zero branches (paper §3.2)."""

    kind = "msc2"


class ASC2Loss(CoCoLoss):
    """Action-spatial counterfactual consistency: cross-entropy + mirror equivariance of the
    future hidden states (paper §3.3)."""

    kind = "asc2"

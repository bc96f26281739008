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
    ``I(A)`` are trained with teacher forcing toward ``Z_{t+K-1}, ..., Z_t``. Sequences
    holding an action without an inverse are masked out (the algebra's validity mask);
    they are not even rolled out.
  - zero: the zero action ``K`` times, trained toward ``Z_t`` at every step.
  ``L_MSC2 = lambda_ref L_ref + lambda_cyc L_cyc + lambda_zero L_zero``.
* ASC2 (``ASC2Loss``): the mirrored branch (width-flipped context and future, mirrored
  actions) is teacher-forced beside the original and
  ``L_mir = SmoothL1(flip_w(H_fut), H~_fut)`` on the hidden states reshaped to the
  ``h x w`` grid. ``L_ASC2 = L_CE + lambda_mir L_mir``.
* ``CoCoLoss``: both, with every teacher-forced branch (reference, zero, inverse,
  mirrored) in one batched forward pass.

Outputs: a TensorDict whose ``loss_*`` entries sum to the training loss; the other
entries (``ce_*``, ``token_acc_ref``, ``cycle_valid_fraction``) are diagnostics.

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

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from ..actions import inverse_sequence
from ..models.tokenizer import VideoTokenizer
from ..models.world_model import CoCoWorldModel
from ..transforms import flip_width

__all__ = ["PredictionLoss", "MSC2Loss", "ASC2Loss", "CoCoLoss"]


def _ce(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean token cross-entropy per sequence: logits ``[B, K, N, V]``, target ``[B, K, N]`` -> ``[B]``."""
    ce = F.cross_entropy(logits.flatten(0, 2).float(), target.flatten(), reduction="none")
    return ce.view(target.shape).mean((1, 2))


class CoCoLoss(LossModule):
    """Reference prediction + MSC2 + ASC2 in one batched teacher-forced pass.

    Args:
        world_model: the :class:`~coco_rl.models.CoCoWorldModel` to train.
        horizon: ``K``, future steps per window (the clip needs ``T >= C - 1 + K``).
        lambda_ref, lambda_cyc, lambda_zero: MSC2 weights (0 disables a branch).
        lambda_mir: ASC2 mirror-equivariance weight (0 disables the mirrored branch).
        lambda_reward, lambda_termination: weights of the reward and termination heads.
        cycle_target: ``"all"`` trains the inverse rollout on every frame back to ``Z_t``;
            ``"last"`` only on ``Z_t`` (the paper's ``d(S~_t, S_t)``).
        cycle_context: where the inverse rollout starts. ``"rollout"`` (the paper): the
            re-tokenized endpoint of the model's own greedy reference rollout. ``"true"``: the
            true frame ``Z_{t+K}`` (and the frames before it), so the cycle term supervises the
            inverse actions with real transitions even while the model's own rollout is wrong.
        cf_fraction: share of the batch that also gets the counterfactual branches (zero,
            inverse, mirror); the reference loss always uses the whole batch. Replay batches
            are random, so the first ``ceil(cf_fraction * B)`` clips are a random subset. Less
            than 1 trades counterfactual signal per step for step time.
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

    def __init__(
        self,
        world_model: CoCoWorldModel,
        horizon: int = 1,
        *,
        lambda_ref: float = 1.0,
        lambda_cyc: float = 1.0,
        lambda_zero: float = 1.0,
        lambda_mir: float = 0.1,
        lambda_reward: float = 1.0,
        lambda_termination: float = 0.1,
        cycle_target: str = "all",
        cf_fraction: float = 1.0,
        cycle_context: str = "rollout",
    ):
        super().__init__()
        if cycle_context not in ("rollout", "true"):
            raise ValueError(f"cycle_context must be 'rollout' or 'true', got {cycle_context!r}")
        if not 0.0 < cf_fraction <= 1.0:
            raise ValueError(f"cf_fraction must be in (0, 1], got {cf_fraction}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if cycle_target not in ("all", "last"):
            raise ValueError(f"cycle_target must be 'all' or 'last', got {cycle_target!r}")
        self.world_model = world_model
        self.horizon = horizon
        self.lambda_ref = lambda_ref
        self.lambda_cyc = lambda_cyc
        self.lambda_zero = lambda_zero
        self.lambda_mir = lambda_mir
        self.lambda_reward = lambda_reward
        self.lambda_termination = lambda_termination
        self.cycle_target = cycle_target
        self.cf_fraction = cf_fraction
        self.cycle_context = cycle_context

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

        sizes = [br[0].shape[0] for br in branches.values()]
        out = model.predict(
            torch.cat([br[0] for br in branches.values()]),
            torch.cat([br[1].to(act.dtype) for br in branches.values()]),
            torch.cat([br[2] for br in branches.values()]),
        )
        parts = dict(zip(branches, out.split(sizes)))
        return self._losses(tensordict, parts, branches, fut, current, valid, b, K)

    @torch.no_grad()
    def _inverse_branch(self, ctx, act, frames, inv_act, valid, c, K):
        """Context and targets of the inverse rollout for the invertible sequences."""
        model = self.world_model
        idx = valid.nonzero().squeeze(-1)
        if self.cycle_context == "true":
            seq = frames[idx, : c + K]  # (b, C + K, N): the real frames up to Z_{t+K}
        else:
            ref = model.transformer.generate(ctx[idx], act[idx])["tokens"]  # greedy, KV cache, no grad
            # the endpoint is decoded and tokenized again, as a real frame would be
            end = model.encode(VideoTokenizer.to_uint8(model.decode(ref[:, -1])))
            seq = torch.cat([ctx[idx], ref[:, :-1], end[:, None]], 1)  # (b, C + K, N)
        inv_ctx = seq[:, K : K + c]
        target = frames[idx, c - 1 : c - 1 + K].flip(1)  # Z_{t+K-1}, ..., Z_t
        return inv_ctx, inv_act[idx], target

    def _losses(self, td, parts, branches, fut, current, valid, b, K) -> TensorDict:
        k = self.tensor_keys
        ref = parts["ref"]
        ce_ref = _ce(ref["logits"], fut)
        out = {"loss_ref": self.lambda_ref * ce_ref.mean(), "ce_ref": ce_ref.mean().detach()}
        out["token_acc_ref"] = (ref["logits"].argmax(-1) == fut).float().mean().detach()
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
            ce_zero = _ce(parts["zero"]["logits"], branches["zero"][2]).mean()
            out["loss_zero"] = self.lambda_zero * ce_zero
            out["ce_zero"] = ce_zero.detach()
        if self.lambda_cyc > 0:
            out["cycle_valid_fraction"] = valid.float().mean()
            if "inv" in parts:
                logits, target = parts["inv"]["logits"], branches["inv"][2]
                if self.cycle_target == "last":
                    logits, target = logits[:, -1:], target[:, -1:]
                # mean over the invertible sequences only (the others are masked out)
                ce_cyc = _ce(logits, target).mean()
                out["ce_cyc"] = ce_cyc.detach()
            else:
                ce_cyc = ref["logits"].sum() * 0.0  # keeps the graph connected
                out["ce_cyc"] = ce_cyc.detach()
            out["loss_cyc"] = self.lambda_cyc * ce_cyc
        if "mir" in branches:
            h = ref["hidden"][: parts["mir"]["hidden"].shape[0]]  # (m, K, N, D)
            g = self.world_model.config.tokenizer.grid
            h_grid = h.reshape(*h.shape[:2], g, g, h.shape[-1])
            flipped = h_grid.flip(3).reshape(h.shape)  # F_w: reverse the width axis of the grid
            l_mir = F.smooth_l1_loss(flipped, parts["mir"]["hidden"])
            out["loss_mir"] = self.lambda_mir * l_mir
            out["mirror_l1"] = l_mir.detach()
        return TensorDict(out, batch_size=[])


class PredictionLoss(CoCoLoss):
    """The baseline: teacher-forced K-step token cross-entropy plus reward and termination
    heads (no counterfactual branch)."""

    def __init__(self, world_model, horizon: int = 1, *, lambda_reward: float = 1.0, lambda_termination: float = 0.1):
        super().__init__(world_model, horizon, lambda_cyc=0.0, lambda_zero=0.0, lambda_mir=0.0,
                         lambda_reward=lambda_reward, lambda_termination=lambda_termination)


class MSC2Loss(CoCoLoss):
    """Multi-step counterfactual consistency: reference + cycle + zero branches (paper §3.2)."""

    def __init__(self, world_model, horizon: int = 1, *, lambda_ref: float = 1.0, lambda_cyc: float = 1.0,
                 lambda_zero: float = 1.0, lambda_reward: float = 1.0, lambda_termination: float = 0.1,
                 cycle_target: str = "all", cf_fraction: float = 1.0, cycle_context: str = "rollout"):
        super().__init__(world_model, horizon, lambda_ref=lambda_ref, lambda_cyc=lambda_cyc, lambda_zero=lambda_zero,
                         lambda_mir=0.0, lambda_reward=lambda_reward, lambda_termination=lambda_termination,
                         cycle_target=cycle_target, cf_fraction=cf_fraction, cycle_context=cycle_context)


class ASC2Loss(CoCoLoss):
    """Action-spatial counterfactual consistency: cross-entropy + mirror equivariance of the
    future hidden states (paper §3.3)."""

    def __init__(self, world_model, horizon: int = 1, *, lambda_mir: float = 0.1, lambda_reward: float = 1.0,
                 lambda_termination: float = 0.1, cf_fraction: float = 1.0):
        if lambda_mir <= 0:
            raise ValueError(f"ASC2Loss needs lambda_mir > 0, got {lambda_mir}")
        super().__init__(world_model, horizon, lambda_cyc=0.0, lambda_zero=0.0, lambda_mir=lambda_mir,
                         lambda_reward=lambda_reward, lambda_termination=lambda_termination, cf_fraction=cf_fraction)

"""The update step (``coco_rl.optim``): checked against a clipped AdamW step written out by hand."""

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from coco_rl.models import CoCoWorldModel, WorldModelConfig
from coco_rl.models.tokenizer import TokenizerConfig, VideoTokenizer
from coco_rl.objectives import LossConfig, TokenizerLoss, make_loss
from coco_rl.optim import TokenizerUpdater, Updater, WorldModelUpdater, warmup_cosine


class _SquaredError(nn.Module):
    """Two loss terms and a diagnostic on a linear map; records the steps it is told."""

    def __init__(self, net):
        super().__init__()
        self.net, self.steps = net, []

    def set_step(self, step):
        self.steps.append(step)

    def forward(self, td):
        err = self.net(td["x"]) - td["y"]
        return TensorDict(loss_a=err.pow(2).mean(), loss_b=0.5 * err.abs().mean(), diag=err.mean(), batch_size=[])


def _adamw_first_step(p, g, lr, wd, betas, eps=1e-8):
    """AdamW's first step from its definition (Loshchilov & Hutter, algorithm 2; bias-corrected moments)."""
    p = p * (1 - lr * wd)
    m_hat = (1 - betas[0]) * g / (1 - betas[0])
    v_hat = (1 - betas[1]) * g * g / (1 - betas[1])
    return p - lr * m_hat / (v_hat.sqrt() + eps)


def test_update_is_one_clipped_adamw_step_written_out_by_hand():
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    ref = copy.deepcopy(net)
    batch = TensorDict(x=torch.randn(8, 3), y=torch.randn(8, 2) * 10, batch_size=[8])  # large errors: the clip acts
    loss = _SquaredError(net)
    updater = Updater(loss, torch.optim.AdamW(net.parameters(), lr=1.0, weight_decay=0.01, betas=(0.9, 0.95)),
                      schedule=lambda step: 0.1 * (step + 1), clip_norm=0.5)
    out = updater.update(batch)

    # by hand: gradient of the sum of the loss_* terms, global norm, clip factor 0.5 / (norm + 1e-6)
    err = ref(batch["x"]) - batch["y"]
    (err.pow(2).mean() + 0.5 * err.abs().mean()).backward()
    grads = [p.grad for p in ref.parameters()]
    norm = math.sqrt(sum(float(g.pow(2).sum()) for g in grads))
    assert norm > 0.5
    scale = 0.5 / (norm + 1e-6)
    for p, p_ref in zip(net.parameters(), ref.parameters()):
        assert torch.allclose(p.grad, p_ref.grad * scale, atol=1e-6)  # the clipped gradient is what stepped
        want = _adamw_first_step(p_ref.detach(), p_ref.grad * scale, lr=0.1, wd=0.01, betas=(0.9, 0.95))
        assert torch.allclose(p.detach(), want, atol=1e-6)
    assert out["grad_norm"].item() == pytest.approx(norm, rel=1e-5)
    assert out["diag"].item() == pytest.approx(float(err.mean().detach()), abs=1e-6) and not out["loss_a"].requires_grad
    assert updater.step == 1 and updater.optimizer.param_groups[0]["lr"] == 0.1
    updater.update(batch)
    assert loss.steps == [0, 1] and updater.optimizer.param_groups[0]["lr"] == pytest.approx(0.2)


def test_world_model_updater_clips_the_transformer_and_decays_only_its_matrices():
    torch.manual_seed(0)
    model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=1))
    g = torch.Generator().manual_seed(0)
    px = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8, generator=g)
    batch = TensorDict(pixels=px[:, :1], action=nn.functional.one_hot(torch.tensor([[0], [2]]), 4),
                       next=TensorDict(pixels=px[:, 1:], reward=torch.zeros(2, 1, 1),
                                       terminated=torch.zeros(2, 1, 1, dtype=torch.bool), batch_size=[2, 1]),
                       batch_size=[2, 1])
    updater = WorldModelUpdater(model, make_loss(LossConfig(kind="baseline"), model, 1), lr=1e-3, weight_decay=0.1, clip_norm=1e-3)
    out = updater.update(batch)
    grads = [p.grad for p in model.transformer.parameters() if p.grad is not None]
    clipped = math.sqrt(sum(float(g.pow(2).sum()) for g in grads))
    assert out["grad_norm"].item() > 1e-3 and clipped == pytest.approx(1e-3, rel=1e-4)
    decay, rest = updater.optimizer.param_groups
    assert decay["weight_decay"] == 0.1 and rest["weight_decay"] == 0.0
    assert decay["betas"] == (0.9, 0.95)
    assert {id(p) for p in updater.params} == {id(p) for p in model.transformer.parameters()}


def test_tokenizer_updater_draws_its_frames_with_the_generator_it_is_given():
    torch.manual_seed(0)
    a = VideoTokenizer(TokenizerConfig.tiny())
    b = copy.deepcopy(a)
    frames = torch.randint(0, 256, (10, 3, 64, 64), dtype=torch.uint8)
    schedule = lambda step: warmup_cosine(step, total=4, peak=1e-3, warmup=2)  # noqa: E731
    ua = TokenizerUpdater(TokenizerLoss(a), lr=1e-3, schedule=schedule)
    ub = TokenizerUpdater(TokenizerLoss(b), lr=1e-3, schedule=schedule)
    ga, gb = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    for _ in range(2):
        ua.update_frames(frames, 4, ga)
        idx = torch.randint(0, 10, (4,), generator=gb)  # the same draw, by hand
        ub.update(TensorDict(pixels=frames[idx], batch_size=[4]))
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert ua.clip_norm is None and ua.optimizer.param_groups[0]["weight_decay"] == 0.0
    assert ua.optimizer.param_groups[0]["lr"] == 1e-3  # step 1 of a 2-step warm-up


def test_updater_errors_name_the_problem():
    net = nn.Linear(2, 1)
    with pytest.raises(ValueError, match="clip_norm must be > 0 or None, got 0"):
        Updater(_SquaredError(net), torch.optim.SGD(net.parameters(), lr=0.1), clip_norm=0)
    with pytest.raises(ValueError, match="no parameters"):
        Updater(_SquaredError(net), torch.optim.SGD(net.parameters(), lr=0.1), params=[])

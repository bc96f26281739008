"""Reference predictors with known controllability, for checking the metrics and as
baselines in reports.

* :class:`SimulatorPredictor`: steps the real MiniGrid simulator from the stored state
  (ARC 1, DE 0).
* :func:`copy_predictor`: repeats the current frame whatever the action (DE 0, ARC at
  chance: it is correct only where the true branch equals the current frame).
* :func:`action_blind_predictor`: returns the logged factual next frame for every action,
  the extreme of "predict from the data, ignore the action" (ARC_ref 1/3 on Mini-SSMB).
* :class:`TokenizerCeiling`: a world model's tokenizer reconstruction of the simulator's
  frame, the best its frames can score (a perfect transformer over that tokenizer).

All follow the ``predict(context, actions) -> [n, K, 3, H, W]`` protocol of
:func:`~coco_rl.metrics.evaluate_controllability` (here ``K = 1``) and are marked
``privileged = True``: they may read the factual ``next`` entries and the simulator
``state``, which the evaluation hides from every other predictor.

Examples:
    >>> import tempfile
    >>> from coco_rl.data import MiniSSMB, make_mini_ssmb
    >>> from coco_rl.metrics import evaluate_controllability
    >>> from coco_rl.evaluation.references import SimulatorPredictor
    >>> root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=50, n_test=60, progress=False)
    >>> table = evaluate_controllability(SimulatorPredictor(), MiniSSMB(root, "test"), progress=False)
    >>> table["ARC_ref"], table["ARC_inv"], table["DE"]
    (1.0, 1.0, 0.0)
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from ..frames import to_uint8
from ..envs.minigrid import MINIGRID_ACTIONS, CoCoMiniGridEnv, MiniGridState

__all__ = ["SimulatorPredictor", "TokenizerCeiling", "copy_predictor", "action_blind_predictor"]


def _check_single_step(actions: torch.Tensor) -> None:
    if actions.ndim != 3 or actions.shape[1] != 1:
        raise ValueError(f"reference predictors take one step: actions [n, 1, n_actions], got {tuple(actions.shape)}")


class SimulatorPredictor:
    """The ground-truth simulator: rebuilds each stored state in MiniGrid and steps it."""

    privileged = True

    def __init__(self, size: int = 8):
        self.env = CoCoMiniGridEnv(size=size)
        self.env.reset(seed=0)

    def __call__(self, context: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        _check_single_step(actions)
        layout = context["state", "layout"].numpy()
        pos = context["state", "agent_pos"].tolist()
        dirs = context["state", "agent_dir"].tolist()
        acts = actions[:, 0].argmax(-1).tolist()
        frames = []
        for i in range(len(acts)):
            self.env.set_state(MiniGridState(layout[i], tuple(pos[i]), dirs[i]))
            self.env.step(MINIGRID_ACTIONS[acts[i]])
            frames.append(self.env.render().transpose(2, 0, 1))
        return torch.from_numpy(np.stack(frames))[:, None]


class TokenizerCeiling:
    """The simulator's next frame, encoded and decoded by ``model``'s tokenizer (uint8):
    what the world model would predict if its transformer chose every token right.

    Examples:
        >>> import tempfile
        >>> from coco_rl.data import MiniSSMB, make_mini_ssmb
        >>> from coco_rl.metrics import evaluate_controllability
        >>> from coco_rl.models import CoCoWorldModel, WorldModelConfig
        >>> root = make_mini_ssmb(tempfile.mkdtemp() + "/d", n_train=20, n_test=8, progress=False)
        >>> model = CoCoWorldModel(WorldModelConfig.preset("tiny", horizon=2))
        >>> table = evaluate_controllability(TokenizerCeiling(model), MiniSSMB(root, "test"), progress=False)
        >>> sorted(table["agent_kept_per_action"])  # every evaluated action and the zero action
        ['forward', 'left', 'noop', 'right']
    """

    privileged = True

    def __init__(self, model, simulator: SimulatorPredictor | None = None):
        self.model = model
        self.simulator = simulator if simulator is not None else SimulatorPredictor()

    @torch.no_grad()
    def __call__(self, context: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        truth = self.simulator(context, actions)  # (n, 1, 3, H, W) uint8
        return to_uint8(self.model.decode(self.model.encode(truth))).cpu()


def copy_predictor(context: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
    """Predict that nothing changes: the current frame for every action."""
    _check_single_step(actions)
    return context["pixels"][:, None]


def action_blind_predictor(context: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
    """Predict the logged factual future, whatever action is asked for."""
    _check_single_step(actions)
    return context["next", "pixels"][:, None]


copy_predictor.privileged = True
action_blind_predictor.privileged = True

"""Evaluations of a world model, shared by the trainer, the eval recipe and the benchmarks.

* :mod:`~coco_rl.evaluation.branch`: Mini-SSMB, where the true next frame of every action
  is known (branch-form ARC, DE; PSNR / SSIM of the factual prediction).
* :mod:`~coco_rl.evaluation.delta`: trajectory datasets, where only the factual future is
  known (delta-form ARC, DE; PSNR / SSIM / LPIPS / FVD of open-loop rollouts).
* :mod:`~coco_rl.evaluation.simulator_reference`: MetaWorld collections replayed and
  branched in the simulator (the true dynamics' scores; branch form against its futures).
* :mod:`~coco_rl.evaluation.references`: reference predictors of known controllability on
  Mini-SSMB (the MiniGrid simulator, copy-frame, action-blind).
* :mod:`~coco_rl.evaluation.recipe`: ``recipes/eval_worldmodel.py``'s options and run.

Each module owns its ``COLUMNS`` (the table's headline metrics), its ``evaluate`` and its
``save_grid`` (a PNG of true vs predicted frames).

Examples:
    >>> from coco_rl.evaluation import branch, delta
    >>> branch.COLUMNS[:2], delta.COLUMNS[:2]
    (('ARC_ref', 'ARC_inv'), ('ARC_ref', 'ARC_inv'))
"""

from . import branch, delta
from .common import save_curves, spread_indices

__all__ = ["branch", "delta", "save_curves", "spread_indices"]

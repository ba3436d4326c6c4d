"""Experiments that train and compare several variants of a run.

* :func:`run_ablation` (``labelfactory experiment ablation``): the same student trained on seen
  GT only / + GBS / + the fused pool / + HPD, evaluated with the nuScenes metric on held-out scenes.
* :func:`~labelfactory.experiments.seeds.run_seeds` (``labelfactory experiment seeds``): a learned
  result (the pool report, the ablation) over several seeds of the learned stages, mean ± spread.

The unseen-class label-pool report (``labelfactory report pool``) is a report over one run:
:mod:`labelfactory.report.pool`.
"""

from labelfactory.experiments.ablation import EXTRA_VARIANTS, VARIANTS, AblationResult, Variant, run_ablation

__all__ = ["EXTRA_VARIANTS", "VARIANTS", "AblationResult", "Variant", "run_ablation"]

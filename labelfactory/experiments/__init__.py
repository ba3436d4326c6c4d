"""Measurements over whole runs: the unseen-class label-pool report and the open-world ablation.

* :func:`pool_report` (``labelfactory report pool``): on held-out scenes, unseen-class quality of
  each label source — GBS, teacher-local, teacher-global — and of the fused pool.
* :func:`run_ablation` (``labelfactory experiment ablation``): the same student trained on seen
  GT only / + GBS / + the fused pool / + HPD, evaluated with the nuScenes metric on held-out scenes.
"""

from labelfactory.experiments.ablation import EXTRA_VARIANTS, VARIANTS, AblationResult, Variant, run_ablation
from labelfactory.experiments.pool import POOL_SOURCES, pool_report, val_frames

__all__ = ["EXTRA_VARIANTS", "POOL_SOURCES", "VARIANTS", "AblationResult", "Variant", "pool_report", "run_ablation", "val_frames"]

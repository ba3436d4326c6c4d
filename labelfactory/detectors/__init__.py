"""2D detection backends of the ``detect2d`` stage.

* :mod:`~labelfactory.detectors.hf`: OWLv2 / OWL-ViT / Grounding DINO through transformers,
  from a local checkpoint folder (optional extra ``labelfactory[detectors]``).
* :mod:`~labelfactory.detectors.file`: detections made elsewhere (COCO JSON, Parquet, SAM3;
  readers in :mod:`~labelfactory.detectors.formats`).
* :mod:`~labelfactory.detectors.simulated`: projected GT with an explicit noise model, tagged
  ``simulated``.
* :mod:`~labelfactory.detectors.dataset`: the dataset's own 2D annotations (score 1.0).

Every backend implements :class:`~labelfactory.detectors.base.Detector2D` and returns a
:class:`~labelfactory.detectors.base.Detections2D`; :func:`~labelfactory.detectors.base.finalize`
keeps the prompted classes and applies clipping, the score floor, per camera and class NMS and
the row order, counting what it drops. A backend module registers itself with ``BACKEND =
Backend(...)`` (:mod:`~labelfactory.detectors.registry`; plugin modules too) and so contributes
its section to the ``[detect2d]`` union (:mod:`~labelfactory.detectors.section`).
"""

from labelfactory.detectors.base import Detections2D, Detector2D, finalize, stable_hash64

__all__ = ["Detections2D", "Detector2D", "finalize", "stable_hash64"]

"""Per-frame prediction records (numpy) of the teacher's and the student's inference.

Both are :class:`~labelfactory.boxes.Boxes` (``boxes`` (N, 7) float64 in the box convention of
:mod:`labelfactory.geometry.boxes`) with a fixed set of fields and a positional constructor;
selection (``d[mask]``, ``d.select(mask)``) and ``cat`` keep the type.
"""

from __future__ import annotations

import numpy as np

from labelfactory.boxes import Boxes
from labelfactory.classes import CLASSES


class _ClassIndexed(Boxes):
    __slots__ = ()

    @property
    def class_names(self) -> list[str]:
        """Names of ``labels`` (indices into :data:`CLASSES`)."""
        return [CLASSES[i] for i in self.labels.tolist()]


class Detections(_ClassIndexed):
    """Detected boxes of one frame: ``scores`` (N,) float32 in [0, 1]; ``labels`` (N,) int64 indices
    into :data:`CLASSES`; ``class_probs`` (N, C) float32 per-class probabilities; ``velocity`` (N, 2)
    m/s (NaN when the model does not predict it)."""

    __slots__ = ()

    def __init__(self, boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, class_probs: np.ndarray,
                 velocity: np.ndarray):
        super().__init__(boxes, scores=scores, labels=labels, class_probs=class_probs, velocity=velocity)

    @classmethod
    def empty(cls, num_classes: int = len(CLASSES)) -> "Detections":
        return cls(np.zeros((0, 7)), np.zeros(0, np.float32), np.zeros(0, np.int64), np.zeros((0, num_classes), np.float32),
                   np.zeros((0, 2)))


class RefinedBoxes(_ClassIndexed):
    """Teacher local-stream output for one frame's proposals, row-aligned with its input boxes.

    ``boxes`` (M, 7) refined boxes; ``class_probs`` (M, C) float32; ``scores`` (M,) the probability of
    each proposal's own class (``class_probs[i, labels[i]]``); ``labels`` (M,) the proposals' input
    classes; ``in_range`` (M,) bool: False for proposals with no cell on the BEV grid, which are
    returned unchanged with score 0 and zero probabilities.
    """

    __slots__ = ()

    def __init__(self, boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, class_probs: np.ndarray,
                 in_range: np.ndarray):
        super().__init__(boxes, scores=scores, labels=labels, class_probs=class_probs, in_range=in_range)

"""Per-frame prediction containers (numpy) returned by the teacher's and the student's inference."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelfactory.classes import CLASSES


@dataclass
class Detections:
    """Detected boxes of one frame.

    ``boxes`` (N, 7) float64 in the box convention; ``scores`` (N,) float32 in [0, 1]; ``labels`` (N,)
    int64 indices into :data:`CLASSES`; ``class_probs`` (N, C) float32 per-class probabilities;
    ``velocity`` (N, 2) m/s (NaN when the model does not predict it).
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_probs: np.ndarray
    velocity: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def class_names(self) -> list[str]:
        return [CLASSES[i] for i in self.labels.tolist()]

    def select(self, mask: np.ndarray) -> "Detections":
        return Detections(self.boxes[mask], self.scores[mask], self.labels[mask], self.class_probs[mask], self.velocity[mask])

    @classmethod
    def empty(cls, num_classes: int = len(CLASSES)) -> "Detections":
        return cls(np.zeros((0, 7)), np.zeros(0, np.float32), np.zeros(0, np.int64), np.zeros((0, num_classes), np.float32),
                   np.zeros((0, 2)))


@dataclass
class RefinedBoxes:
    """Teacher local-stream output for one frame's proposals, row-aligned with its input boxes.

    ``boxes`` (M, 7) refined boxes; ``class_probs`` (M, C) float32; ``scores`` (M,) the probability of
    each proposal's own class (``class_probs[i, labels[i]]``); ``labels`` (M,) the proposals' input
    classes; ``in_range`` (M,) bool: False for proposals with no cell on the BEV grid, which are
    returned unchanged with score 0 and zero probabilities.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_probs: np.ndarray
    in_range: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def class_names(self) -> list[str]:
        return [CLASSES[i] for i in self.labels.tolist()]

    def select(self, mask: np.ndarray) -> "RefinedBoxes":
        return RefinedBoxes(self.boxes[mask], self.scores[mask], self.labels[mask], self.class_probs[mask], self.in_range[mask])

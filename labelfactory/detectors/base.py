"""The 2D detection batch container, the backend protocol and the shared post-processing.

Every backend returns a :class:`Detections2D` for one frame (all its cameras at once);
:func:`finalize` then applies the stage-wide rules in one place: keep the prompted classes, clip
to the image, drop zero-area boxes, the score floor, per camera and class NMS, and a
deterministic row order, so ``det_id = "<frame_id>:<camera>:<k>"`` is stable across reruns. What
it drops it reports per reason and class (:data:`NOT_IN_SPLIT`, :data:`CLIPPED`, ``score<t``,
:data:`NMS`) to a ``count(reason, class_name, n)`` callable, the stage's ``ctx.count_dropped``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import numpy as np
import pyarrow as pa

from labelfactory.data.frame import Frame
from labelfactory.errors import DataError
from labelfactory.schemas import DETECTIONS_2D


@dataclass(frozen=True)
class Detections2D:
    """N 2D detections of one frame.

    ``cameras`` (N,) camera names; ``boxes`` (N, 4) float64 ``(x1, y1, x2, y2)`` pixels of the
    camera's original image (x right, y down, origin at the top-left corner of the top-left
    pixel); ``scores`` (N,) float64 in [0, 1]; ``class_names`` (N,) detection-class names.
    """

    cameras: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    class_names: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        n = boxes.shape[0]
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "scores", np.asarray(self.scores, dtype=np.float64).reshape(n))
        object.__setattr__(self, "cameras", _strings(self.cameras, n, "cameras"))
        object.__setattr__(self, "class_names", _strings(self.class_names, n, "class_names"))

    def __len__(self) -> int:
        return self.boxes.shape[0]

    @classmethod
    def empty(cls) -> "Detections2D":
        return cls(np.zeros(0, dtype=object), np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=object))

    @classmethod
    def for_camera(cls, camera: str, boxes: np.ndarray, scores: np.ndarray, class_names) -> "Detections2D":
        """Detections of a single camera: ``boxes`` (N, 4), ``scores`` (N,), ``class_names`` (N,)."""
        n = np.asarray(boxes).reshape(-1, 4).shape[0]
        return cls(np.full(n, camera, dtype=object), boxes, scores, class_names)

    @classmethod
    def concat(cls, parts: list["Detections2D"]) -> "Detections2D":
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.cameras for p in parts]),
            np.concatenate([p.boxes for p in parts]),
            np.concatenate([p.scores for p in parts]),
            np.concatenate([p.class_names for p in parts]),
        )

    def select(self, index: np.ndarray) -> "Detections2D":
        """Rows ``index`` (a bool mask or integer indices), in that order."""
        return Detections2D(self.cameras[index], self.boxes[index], self.scores[index], self.class_names[index])

    def to_table(self, frame_id: str, detector: str, detector_version: str) -> pa.Table:
        """The rows in :data:`labelfactory.schemas.DETECTIONS_2D`; ``det_id`` numbers the
        detections of each camera ``0..`` in the current row order."""
        n = len(self)
        k = np.zeros(n, dtype=np.int64)
        for cam in np.unique(self.cameras) if n else ():
            idx = np.flatnonzero(self.cameras == cam)
            k[idx] = np.arange(idx.size)
        det_ids = [f"{frame_id}:{cam}:{i}" for cam, i in zip(self.cameras, k)]
        box = self.boxes.astype(np.float32)
        return pa.Table.from_arrays(
            [
                pa.array(det_ids, pa.string()),
                pa.array([frame_id] * n, pa.string()),
                pa.array(self.cameras.tolist(), pa.string()),
                pa.array(box[:, 0]),
                pa.array(box[:, 1]),
                pa.array(box[:, 2]),
                pa.array(box[:, 3]),
                pa.array(self.class_names.tolist(), pa.string()),
                pa.array(self.scores.astype(np.float32)),
                pa.array([detector] * n, pa.string()),
                pa.array([detector_version] * n, pa.string()),
            ],
            schema=DETECTIONS_2D,
        )


def _strings(values, n: int, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=object).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"Detections2D.{name} has {arr.shape[0]} entries for {n} boxes")
    return arr


#: drop reasons of :func:`finalize`: a class in neither list of the split (not prompted), a box
#: with no area inside its image, a box suppressed by the 2D NMS (the score floor is ``score<t``).
NOT_IN_SPLIT, CLIPPED, NMS = "not in split", "clipped away", "nms"


@runtime_checkable
class Detector2D(Protocol):
    """A 2D detection backend, built once per shard by the stage's ``setup``.

    ``name`` / ``version`` go into the ``detector`` / ``detector_version`` columns.
    ``classes``: the prompted classes it was built for (detections of other classes are dropped
    and counted by :func:`finalize`). ``apply_nms`` is False for backends whose boxes are distinct
    objects by construction (dataset annotations), True otherwise.
    """

    name: str
    version: str
    classes: tuple[str, ...]
    apply_nms: bool

    def detect(self, frame: Frame) -> Detections2D:
        """Detections of every camera of ``frame`` (un-clipped, un-thresholded is fine)."""
        ...


Count = Callable[[str, str, int], None]


def _no_count(reason: str, class_name: str, n: int) -> None:
    return None


def _count_dropped(count: Count, reason: str, dets: Detections2D, keep: np.ndarray) -> None:
    """Report the rows of ``dets`` not in ``keep`` (a bool mask) per class under ``reason``."""
    names, n = np.unique(dets.class_names[~keep].astype(str), return_counts=True)
    for name, k in zip(names.tolist(), n.tolist()):
        count(reason, name, int(k))


def finalize(dets: Detections2D, frame: Frame, *, min_score: float, nms_iou: float | None,
             classes: tuple[str, ...] | None = None, count: Count = _no_count) -> Detections2D:
    """Apply the stage-wide post-processing to one frame's detections.

    1. Detections of a class not in ``classes`` (the prompted classes; None: keep all) are dropped.
    2. Non-finite boxes or scores raise :class:`DataError` (a backend bug or corrupt input).
    3. Boxes are clipped to their camera's image, ``[0, width] x [0, height]``; boxes with zero
       area inside the image are dropped.
    4. Detections with ``score < min_score`` are dropped.
    5. Greedy NMS per (camera, class) at IoU ``nms_iou`` (skipped when None or >= 1).
    6. Rows are ordered by camera (the frame's camera order), then score descending, then
       ``x1, y1, x2, y2, class_name``, which makes ``det_id`` deterministic.

    Every drop of steps 1 and 3-5 is reported as ``count(reason, class_name, n)``.
    """
    if not len(dets):
        return dets
    if classes is not None:
        wanted = np.isin(dets.class_names, np.asarray(classes, dtype=object))
        _count_dropped(count, NOT_IN_SPLIT, dets, wanted)
        dets = dets.select(wanted)
        if not len(dets):
            return dets
    where = f"frame {frame.frame_id}"
    if not (np.all(np.isfinite(dets.boxes)) and np.all(np.isfinite(dets.scores))):
        raise DataError("detector returned NaN/inf boxes or scores", where=where,
                        fix="check the detector output (or the imported detections file) for this frame")
    cam_index = {cam.name: i for i, cam in enumerate(frame.cameras)}
    unknown = sorted(set(dets.cameras.tolist()) - set(cam_index))
    if unknown:
        raise DataError(f"detections for cameras {unknown} that the frame does not have (has {list(cam_index)})",
                        where=where, fix="map the detections to the frame's camera names")
    cam_idx = np.array([cam_index[c] for c in dets.cameras], dtype=np.int64)
    size = np.array([[c.width, c.height] for c in frame.cameras], dtype=np.float64)[cam_idx]  # (N, 2)
    boxes = dets.boxes.copy()
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, size[:, :1])
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, size[:, 1:])
    inside = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    keep = inside & (dets.scores >= min_score)
    _count_dropped(count, CLIPPED, dets, inside)
    _count_dropped(count, f"score<{min_score:g}", dets, keep | ~inside)
    dets = Detections2D(dets.cameras, boxes, dets.scores, dets.class_names).select(keep)
    cam_idx = cam_idx[keep]
    if nms_iou is not None and nms_iou < 1.0 and len(dets):
        from labelfactory.geometry.nms import batched_nms_2d

        keys = np.char.add(np.char.add(cam_idx.astype(str), "|"), dets.class_names.astype(str))
        _, groups = np.unique(keys, return_inverse=True)
        kept = np.asarray(batched_nms_2d(dets.boxes, dets.scores, groups.reshape(-1).astype(np.int64), nms_iou),
                          dtype=np.int64)
        survived = np.zeros(len(dets), dtype=bool)
        survived[kept] = True
        _count_dropped(count, NMS, dets, survived)
        dets, cam_idx = dets.select(kept), cam_idx[kept]
    order = np.lexsort((dets.class_names.astype(str), dets.boxes[:, 3], dets.boxes[:, 2], dets.boxes[:, 1],
                        dets.boxes[:, 0], -dets.scores, cam_idx))
    return dets.select(order)


def stable_hash64(text: str) -> int:
    """A 64-bit hash of ``text`` that is the same in every process (unlike ``hash()``)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")


def file_digest(paths, chunk: int = 1 << 20) -> str:
    """First 12 hex digits of the sha256 over the contents of ``paths`` (in the given order)."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    return h.hexdigest()[:12]

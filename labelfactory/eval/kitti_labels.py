"""KITTI object label files (``label_2`` format) from LiDAR boxes, and back.

One line per object, 15 fields plus an optional score::

    type truncated occluded alpha  x1 y1 x2 y2  h w l  x y z  rotation_y  [score]

``x y z`` is the **bottom-face centre** in the label frame (KITTI: rectified camera 0; x
right, y down, z forward), ``h w l`` the extents (``l`` along the heading), ``rotation_y`` the
heading about the camera +y axis (the object's length axis is ``(cos ry, 0, -sin ry)``),
``alpha = ry - atan2(x, z)`` the observation angle, ``x1 y1 x2 y2`` the image rectangle.

The conversion is the exact inverse of :func:`labelfactory.data.kitti.labels_to_boxes`: the
centre is ``location - (0, h/2, 0)`` mapped with ``inv(lidar2rect)``, the LiDAR yaw is the xy
heading of ``inv(lidar2rect) @ (cos ry, 0, -sin ry)``. Exported predictions carry
``truncated = 0`` and ``occluded = 0`` (KITTI's evaluation only reads them for GT).

Types: car -> Car, truck -> Truck, pedestrian -> Pedestrian, bicycle -> Cyclist; classes KITTI
does not have are written with their detection-class name (e.g. ``bus``), which the importer
reads back. ``DontCare`` / ``Misc`` / ``Tram`` import with an empty class name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from labelfactory.boxes import Boxes
from labelfactory.classes import CLASS_INDEX
from labelfactory.data.frame import Camera
from labelfactory.data.kitti import KITTI_TYPE_MAP
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.boxes import as_boxes, normalize_yaw, transform_points
from labelfactory.geometry.projection import box_to_image_rect

#: Detection class -> KITTI type for the classes KITTI annotates.
KITTI_EXPORT_TYPES: dict[str, str] = {"car": "Car", "truck": "Truck", "pedestrian": "Pedestrian", "bicycle": "Cyclist"}


@dataclass(frozen=True)
class KittiLabels:
    """Columns of a label file. ``kitti_type``/``name`` (N,) str (``name`` = detection class or
    ''); ``truncated`` (N,); ``occluded`` (N,) int; ``alpha`` (N,) rad; ``bbox`` (N, 4) px;
    ``hwl`` (N, 3) m; ``location`` (N, 3) bottom centre m; ``rotation_y`` (N,) rad; ``score``
    (N,), NaN when the file has no score column."""

    kitti_type: np.ndarray
    name: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    hwl: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return int(self.location.shape[0])

    def select(self, keep: np.ndarray) -> "KittiLabels":
        """The rows ``keep`` (a boolean mask or an index array) of every column."""
        return KittiLabels(**{k: getattr(self, k)[keep] for k in self.__dataclass_fields__})


def _type_of(name: str) -> str:
    if name not in CLASS_INDEX:
        raise UnknownClassError(f"unknown detection class {name!r}", where="KITTI export",
                                fix="use the classes of labelfactory.classes.CLASSES")
    return KITTI_EXPORT_TYPES.get(name, name)


def _class_of(kitti_type: str, where: str) -> str:
    if kitti_type in KITTI_TYPE_MAP:
        return KITTI_TYPE_MAP[kitti_type] or ""
    if kitti_type in CLASS_INDEX:
        return kitti_type
    raise UnknownClassError(f"unknown KITTI type {kitti_type!r}", where=where,
                            fix=f"use a KITTI type ({', '.join(KITTI_TYPE_MAP)}) or a detection class name")


def _heading_to_rotation_y(yaw: np.ndarray, rect2lidar: np.ndarray) -> np.ndarray:
    """``ry`` whose length axis ``(cos ry, 0, -sin ry)`` maps to LiDAR heading ``yaw`` (xy)."""
    m0, m2 = rect2lidar[:3, 0], rect2lidar[:3, 2]
    forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    # cos(ry) (n . m0) - sin(ry) (n . m2) = 0  ->  (cos ry, sin ry) ~ (n . m2, n . m0)
    ry = np.arctan2(normal @ m0[:2], normal @ m2[:2])
    ahead = np.cos(ry) * (forward @ m0[:2]) - np.sin(ry) * (forward @ m2[:2])
    return normalize_yaw(np.where(ahead < 0, ry + np.pi, ry))


def boxes_to_kitti(
    boxes: np.ndarray,
    names: Sequence[str] | np.ndarray,
    camera: Camera,
    lidar2rect: np.ndarray | None = None,
    scores: np.ndarray | None = None,
) -> tuple[KittiLabels, np.ndarray]:
    """KITTI labels of LiDAR boxes ``(N, 7)`` and the (N,) mask of boxes visible in ``camera``.

    ``lidar2rect`` (4, 4): LiDAR -> label frame (KITTI: ``R0_rect @ Tr_velo_to_cam``); default
    ``camera.lidar2cam``. The 2D boxes come from
    :func:`labelfactory.geometry.projection.box_to_image_rect` with ``camera``.
    """
    b = as_boxes(boxes)
    n = b.shape[0]
    names = np.asarray(names, dtype=str).reshape(-1)
    if names.shape[0] != n:
        raise DataError(f"{n} boxes but {names.shape[0]} names", where="KITTI export", fix="one name per box")
    to_rect = np.asarray(camera.lidar2cam if lidar2rect is None else lidar2rect, dtype=np.float64)
    rect2lidar = np.linalg.inv(to_rect)
    centre = transform_points(b[:, :3], to_rect)
    location = centre + np.stack([np.zeros(n), b[:, 5] / 2, np.zeros(n)], axis=1)
    ry = _heading_to_rotation_y(b[:, 6], rect2lidar)
    rects, visible = box_to_image_rect(b, camera.K, camera.lidar2cam, camera.width, camera.height)
    labels = KittiLabels(
        kitti_type=np.array([_type_of(c) for c in names.tolist()], dtype=str).reshape(n),
        name=names,
        truncated=np.zeros(n),
        occluded=np.zeros(n, dtype=np.int64),
        alpha=normalize_yaw(ry - np.arctan2(location[:, 0], location[:, 2])),
        bbox=rects,
        hwl=b[:, [5, 4, 3]],
        location=location,
        rotation_y=ry,
        score=np.full(n, np.nan) if scores is None else np.asarray(scores, dtype=np.float64).reshape(n),
    )
    return labels, visible


def kitti_to_boxes(labels: KittiLabels, lidar2rect: np.ndarray) -> np.ndarray:
    """LiDAR boxes ``(N, 7)`` of KITTI labels (same math as ``labelfactory.data.kitti``)."""
    n = len(labels)
    rect2lidar = np.linalg.inv(np.asarray(lidar2rect, dtype=np.float64))
    centre_rect = labels.location - np.stack([np.zeros(n), labels.hwl[:, 0] / 2, np.zeros(n)], axis=1)
    ry = labels.rotation_y
    heading = np.stack([np.cos(ry), np.zeros(n), -np.sin(ry)], axis=1) @ rect2lidar[:3, :3].T
    out = np.empty((n, 7))
    out[:, :3] = transform_points(centre_rect, rect2lidar)
    out[:, 3:6] = labels.hwl[:, [2, 1, 0]]
    out[:, 6] = normalize_yaw(np.arctan2(heading[:, 1], heading[:, 0]))
    return out


def _number(value: float, decimals: int) -> str:
    """``value`` with ``decimals`` places; a value that rounds to zero is written without a sign."""
    text = f"{value:.{decimals}f}"
    return text.lstrip("-") if float(text) == 0 else text


def kitti_label_lines(labels: KittiLabels, decimals: int = 4, score_decimals: int | None = None) -> list[str]:
    """Text lines of ``labels``; floats with ``decimals`` places (OpenPCDet's results use 4, KITTI's
    label files 2), the score with ``score_decimals`` (default ``decimals``)."""
    score_decimals = decimals if score_decimals is None else score_decimals
    lines = []
    for i in range(len(labels)):
        nums = [labels.alpha[i], *labels.bbox[i], *labels.hwl[i], *labels.location[i], labels.rotation_y[i]]
        fields = [str(labels.kitti_type[i]), _number(labels.truncated[i], decimals), str(int(labels.occluded[i]))]
        fields += [_number(v, decimals) for v in nums]
        if not np.isnan(labels.score[i]):
            fields.append(_number(labels.score[i], score_decimals))
        lines.append(" ".join(fields))
    return lines


def write_kitti_labels(
    path: str | Path,
    boxes: np.ndarray,
    names: Sequence[str] | np.ndarray,
    camera: Camera,
    lidar2rect: np.ndarray | None = None,
    scores: np.ndarray | None = None,
    visible_only: bool = True,
    decimals: int = 4,
) -> np.ndarray:
    """Write one frame's label file; returns the (N,) mask of the boxes written.

    ``visible_only``: write only boxes whose projection overlaps the image (KITTI labels are
    per image); the returned mask says which ones, nothing is dropped unreported.
    """
    labels, visible = boxes_to_kitti(boxes, names, camera, lidar2rect, scores)
    keep = visible if visible_only else np.ones(len(labels), dtype=bool)
    subset = labels.select(keep)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "\n".join(kitti_label_lines(subset, decimals))
    path.write_text(text + "\n" if text else "")
    return keep


def parse_kitti_labels(text: str, where: str = "KITTI labels") -> KittiLabels:
    """Parse label-file text (15 or 16 fields per line; blank lines ignored)."""
    rows, types = [], []
    for i, line in enumerate(text.splitlines(), start=1):
        f = line.split()
        if not f:
            continue
        if len(f) not in (15, 16):
            raise DataError(f"line {i}: {len(f)} fields, expected 15 or 16", where=where,
                            fix="type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]")
        try:
            rows.append([float(v) for v in f[1:]] + ([np.nan] if len(f) == 15 else []))
        except ValueError as exc:
            raise DataError(f"line {i}: {exc}", where=where, fix="fields 2-16 must be numbers") from None
        types.append(f[0])
    a = np.array(rows, dtype=np.float64).reshape(-1, 15)
    return KittiLabels(
        kitti_type=np.array(types, dtype=str),
        name=np.array([_class_of(t, where) for t in types], dtype=str),
        truncated=a[:, 0],
        occluded=a[:, 1].astype(np.int64),
        alpha=a[:, 2],
        bbox=a[:, 3:7],
        hwl=a[:, 7:10],
        location=a[:, 10:13],
        rotation_y=a[:, 13],
        score=a[:, 14],
    )


def read_kitti_labels(path: str | Path, lidar2rect: np.ndarray) -> Boxes:
    """A label file as LiDAR :class:`~labelfactory.boxes.Boxes`: ``boxes`` (N, 7), ``classes`` (N,)
    str ('' for DontCare/Misc/Tram) and ``scores`` (N,) (NaN without a score column)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError("label file not found", where=path, fix="check the path") from None
    labels = parse_kitti_labels(text, where=str(path))
    return Boxes(kitti_to_boxes(labels, lidar2rect), classes=labels.name, scores=labels.score)

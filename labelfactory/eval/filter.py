"""Box filtering before evaluation (devkit ``add_center_dist`` + ``filter_eval_boxes``).

Applied to GT **and** predictions, in this order:

1. class range: keep a box iff ``sqrt(ego_x^2 + ego_y^2) < class_range[name]`` (strict), with
   ``ego_translation`` = box centre minus the ego position of the sample's LIDAR_TOP keyframe;
2. points: drop boxes with ``num_pts == 0`` (predictions carry -1, so only GT is affected);
3. bike racks (optional): drop bicycle / motorcycle boxes whose centre lies inside one of the
   sample's ``static_object.bicycle_rack`` boxes (closed faces, as ``points_in_box``).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.errors import ConfigError, DataError
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
from labelfactory.geometry.boxes import as_boxes, points_in_boxes

#: Classes removed when their centre is inside a bicycle rack.
BIKE_RACK_CLASSES: tuple[str, ...] = ("bicycle", "motorcycle")


def with_ego_translation(boxes: EvalBoxes, ego_position: Mapping[str, np.ndarray]) -> EvalBoxes:
    """Set ``ego_translation = translation - ego_position[sample]`` (devkit ``add_center_dist``).

    ``ego_position``: sample id -> (3,) ego translation in the boxes' frame (the ``ego_pose``
    translation of the sample's LIDAR_TOP keyframe for global boxes).
    """
    missing = sorted(set(np.unique(boxes.sample).tolist()) - set(ego_position))
    if missing:
        raise DataError(
            f"no ego position for {len(missing)} sample(s), e.g. {missing[0]!r}",
            where=boxes.source,
            fix="pass the ego pose translation of every sample",
        )
    uniq, inverse = np.unique(boxes.sample, return_inverse=True)
    table = np.array([np.asarray(ego_position[s], dtype=np.float64).reshape(3) for s in uniq.tolist()]).reshape(-1, 3)
    ego = boxes.translation - table[inverse]
    return EvalBoxes(
        sample=boxes.sample, name=boxes.name, translation=boxes.translation, size=boxes.size, yaw=boxes.yaw,
        velocity=boxes.velocity, attribute=boxes.attribute, score=boxes.score, num_pts=boxes.num_pts,
        ego_translation=ego, source=boxes.source,
    )


def ego_distance(boxes: EvalBoxes) -> np.ndarray:
    """xy distance (m) of each box to the ego vehicle, (N,) (devkit ``EvalBox.ego_dist``)."""
    e = boxes.ego_translation
    return np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2)


def class_range_mask(boxes: EvalBoxes, class_range: Mapping[str, float] = CVPR_2019_CLASS_RANGE) -> np.ndarray:
    """(N,) bool: boxes closer to the ego vehicle than their class range (strict ``<``)."""
    max_dist = np.zeros(len(boxes))
    for c in CLASSES:
        rows = boxes.name == c
        if not rows.any():
            continue
        if c not in class_range:
            raise ConfigError(f"no class range for {c!r}", where="eval class_range",
                              fix="give a range for every detection class (see DetectionConfig.cvpr_2019())")
        max_dist[rows] = float(class_range[c])
    return ego_distance(boxes) < max_dist


def bike_rack_mask(boxes: EvalBoxes, bike_racks: Mapping[str, np.ndarray]) -> np.ndarray:
    """(N,) bool: False for bicycles / motorcycles whose centre is inside a rack of their sample.

    ``bike_racks``: sample id -> rack boxes ``(K, 7)`` in labelfactory's convention
    ``(x, y, z, l, w, h, yaw)``, in the same frame as ``boxes.translation``.
    """
    keep = np.ones(len(boxes), dtype=bool)
    cycles = np.zeros(len(boxes), dtype=bool)
    for c in BIKE_RACK_CLASSES:
        cycles |= boxes.name == c
    for sample in np.unique(boxes.sample[cycles]).tolist():
        racks = bike_racks.get(sample)
        if racks is None or len(racks) == 0:
            continue
        racks = as_boxes(racks, f"bike racks of sample {sample!r}")
        rows = np.flatnonzero(cycles & (boxes.sample == sample))
        inside = points_in_boxes(boxes.translation[rows], racks).any(axis=0)
        keep[rows[inside]] = False
    return keep


def filter_eval_boxes(
    boxes: EvalBoxes,
    class_range: Mapping[str, float] = CVPR_2019_CLASS_RANGE,
    bike_racks: Mapping[str, np.ndarray] | None = None,
) -> EvalBoxes:
    """The devkit's filtering (module docstring); returns the kept rows in their order."""
    keep = class_range_mask(boxes, class_range) & (boxes.num_pts != 0)
    if bike_racks:
        keep &= bike_rack_mask(boxes, bike_racks)
    return boxes.select(keep)

"""labelfactory.geometry: the box convention and vectorised geometry on it.

* :mod:`~labelfactory.geometry.boxes`: the ``(x, y, z, l, w, h, yaw)`` convention, corners,
  rotations about +z, points-in-boxes, rigid transforms of points and boxes.
* :mod:`~labelfactory.geometry.rotations`: quaternions ``(w, x, y, z)``, rotation matrices, yaw
  (the devkit-exact ``quaternion_yaw``).
* :mod:`~labelfactory.geometry.poses`: 4x4 rigid poses from translation + quaternion, inverse.
* :mod:`~labelfactory.geometry.projection`: lidar -> image projection, in-front tests, the
  image-clipped 2D rectangle of a 3D box.
* :mod:`~labelfactory.geometry.iou`: exact rotated BEV / 3D IoU and image-box IoU.
* :mod:`~labelfactory.geometry.nms`: class-agnostic and class-aware NMS (BEV, 3D, image).
* :mod:`~labelfactory.geometry.o3d`: Open3D oriented-bounding-box conversion (lazy import).
"""

from labelfactory.geometry.boxes import (
    BOX_COLUMNS,
    BOX_CONVENTION,
    BOX_DIM,
    BOX_EDGES,
    as_boxes,
    bev_corners,
    box_corners,
    count_points_in_boxes,
    normalize_yaw,
    points_in_boxes,
    points_to_box_local,
    rotation_z,
    transform_boxes,
    transform_points,
)
from labelfactory.geometry.iou import (
    bev_iou,
    bev_iou_paired,
    bev_overlap_area,
    bev_overlap_area_paired,
    iou_2d,
    iou_2d_paired,
    iou_3d,
    iou_3d_paired,
    validate_boxes,
    validate_rects,
)
from labelfactory.geometry.nms import batched_nms_2d, class_aware_nms, nms_2d, nms_bev
from labelfactory.geometry.o3d import from_o3d_obb, to_o3d_obb
from labelfactory.geometry.projection import (
    MIN_DEPTH,
    box_to_image_rect,
    in_front,
    in_image,
    project_points,
    unproject,
)

__all__ = [
    "BOX_COLUMNS", "BOX_CONVENTION", "BOX_DIM", "BOX_EDGES", "MIN_DEPTH",
    "as_boxes", "batched_nms_2d", "bev_corners", "bev_iou", "bev_iou_paired", "bev_overlap_area",
    "bev_overlap_area_paired", "box_corners", "box_to_image_rect", "class_aware_nms",
    "count_points_in_boxes", "from_o3d_obb", "in_front", "in_image", "iou_2d", "iou_2d_paired",
    "iou_3d", "iou_3d_paired", "nms_2d", "nms_bev", "normalize_yaw", "points_in_boxes",
    "points_to_box_local", "project_points", "rotation_z", "to_o3d_obb", "transform_boxes",
    "transform_points", "unproject", "validate_boxes", "validate_rects",
]

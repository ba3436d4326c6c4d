"""labelfactory.geometry: the box convention and vectorised geometry on it.

Import from the modules (one home per name):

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

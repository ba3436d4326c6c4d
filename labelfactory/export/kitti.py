"""``kitti``: the pool as KITTI object label files, ``label_2/<frame>.txt`` plus ``calib/<frame>.txt``.

One line per box in the label (rectified camera) frame with the score column
(:mod:`labelfactory.eval.kitti_labels`: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z
rotation_y score``), floats with KITTI's 2 decimals, the score with 4. Boxes whose projection
misses the camera image are not written (KITTI labels are per image); ``export.json`` counts them.

* A KITTI run (``dataset.kind = "kitti"``): the camera is ``CAM2``, the label frame and
  ``calib/`` are the frame's own calibration (the calib file is copied). A seen-GT row of the pool
  (``source = "gt"``, whose parent is the GT id ``<frame>:<k>``, ``k`` the line index) takes
  ``truncated``, ``occluded``, ``alpha`` and the 2D box from line ``k`` of the original label file
  (they are annotations, not geometry) and its 3D fields from the pool, so its numeric fields equal
  the original line byte for byte.
* Other datasets: the frame's first camera (``dataset.cameras`` order; for nuScenes
  ``CAM_FRONT``, as nuscenes-devkit's ``export_kitti.py``); the label frame is that camera's frame
  (``lidar2cam``), and ``calib/`` holds ``P0..P3 = [K | 0]``, ``R0_rect = I``,
  ``Tr_velo_to_cam = lidar2cam[:3]`` (so ``P2 @ R0_rect @ Tr_velo_to_cam = K @ lidar2cam``).
  ``truncated`` and ``occluded`` are 0 (KITTI's evaluation reads them for GT only).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

from labelfactory.boxes import Boxes
from labelfactory.data.frame import Camera, Frame
from labelfactory.data.kitti import KITTI_CAMERA
from labelfactory.eval.kitti import KittiFiles, kitti_files
from labelfactory.eval.kitti_labels import KittiLabels, boxes_to_kitti, kitti_label_lines, parse_kitti_labels
from labelfactory.export import ExportFormat
from labelfactory.export.pool import Pool

DECIMALS = 2
SCORE_DECIMALS = 4


def _annotated_fields(labels: KittiLabels, visible: np.ndarray, rows: Boxes, lines: list[str],
                      frame_id: str) -> tuple[KittiLabels, np.ndarray]:
    """``labels`` with the annotated fields of the seen-GT rows copied from their label ``lines``."""
    cols = {k: getattr(labels, k).copy() for k in ("truncated", "occluded", "alpha", "bbox")}
    visible = visible.copy()
    parents = rows.parents if rows.has("parents") else [[]] * len(rows)
    for i, (source, parent) in enumerate(zip(rows.sources, parents)):
        gt_id = str(parent[0]) if source == "gt" and len(parent) == 1 else ""
        head, _, index = gt_id.rpartition(":")
        if head != frame_id or not index.isdigit() or int(index) >= len(lines):
            continue
        original = parse_kitti_labels(lines[int(index)], where=f"label file of frame {frame_id}, line {int(index) + 1}")
        for k in cols:
            cols[k][i] = getattr(original, k)[0]
        visible[i] = True
    return dataclasses.replace(labels, **cols), visible


def _calib_text(camera: Camera) -> str:
    def row(name: str, m: np.ndarray) -> str:
        return f"{name}: " + " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64).reshape(-1))

    p = np.concatenate([camera.K, np.zeros((3, 1))], axis=1)
    lines = [row(f"P{k}", p) for k in range(4)]
    lines += [row("R0_rect", np.eye(3)), row("Tr_velo_to_cam", camera.lidar2cam[:3]),
              row("Tr_imu_to_velo", np.eye(4)[:3])]
    return "\n".join(lines) + "\n"


def frame_labels(files: KittiFiles | None, frame: Frame, rows: Boxes) -> tuple[KittiLabels, np.ndarray, Camera, np.ndarray]:
    """``rows`` of ``frame`` as KITTI labels (see the module docstring), the (N,) mask of the rows in
    the image, the camera and the LiDAR -> label frame transform (4, 4). ``files``: the KITTI files
    of a KITTI run, else None. The frame must have a camera."""
    camera = frame.camera(KITTI_CAMERA) if files else frame.cameras[0]
    lidar2rect = files.lidar2rect(frame.frame_id) if files else camera.lidar2cam
    labels, visible = boxes_to_kitti(rows.boxes, rows.classes.astype(str), camera, lidar2rect, rows.scores)
    if files and np.any(rows.sources == "gt"):  # unlabelled KITTI data (no label_2/) has no GT rows
        labels, visible = _annotated_fields(labels, visible, rows, files.label_lines(frame.frame_id), frame.frame_id)
    return labels, visible, camera, lidar2rect


def write(pool: Pool, out_dir: Path) -> list[Path]:
    files: KittiFiles | None = kitti_files(pool.config)
    (out_dir / "label_2").mkdir(parents=True, exist_ok=True)
    (out_dir / "calib").mkdir(parents=True, exist_ok=True)
    paths = []
    for frame, b in pool:
        if not frame.cameras:
            pool.leave_out("frame has no camera", len(b))
            continue
        fid = frame.frame_id
        labels, visible, camera, _ = frame_labels(files, frame, b)
        pool.leave_out("outside the camera image", int(np.sum(~visible)))
        label_path, calib_path = out_dir / "label_2" / f"{fid}.txt", out_dir / "calib" / f"{fid}.txt"
        text = "\n".join(kitti_label_lines(labels.select(visible), DECIMALS, SCORE_DECIMALS))
        label_path.write_text(text + "\n" if text else "")
        if files:
            shutil.copyfile(files.calib_path(fid), calib_path)
        else:
            calib_path.write_text(_calib_text(camera))
        paths += [label_path, calib_path]
    return paths


FORMAT = ExportFormat("kitti", write, "KITTI object label_2/*.txt (camera frame, score column) + calib/*.txt")

"""ingest: build the frame index from a dataset adapter — the root of the DAG.

One row per frame (schemas.FRAMES): ids, sensor file paths, calibration, poses and GT boxes in the
box convention. Every frame is validated here (points readable and finite, at least one camera,
images present) so later stages can trust the index. Points farther than ``dataset.max_range``
(metres from the sensor) are corrupt returns: every reader drops them (the row's ``max_range``;
``num_points`` counts the rest, ``points_dropped`` them) and ingest logs a warning per frame with
their count. With ``dataset.sweeps > 1`` the row also holds
the frame's past sweeps (paths, timestamps, sweep -> lidar transforms), each file checked here
the same way, so workers accumulate them without the dataset's tables.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from labelfactory.config import Section
from labelfactory.data.frame import read_points
from labelfactory.data.rows import frame_to_row, frames_table
from labelfactory.errors import DataError
from labelfactory.imageio import read_image
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import FRAMES

log = logging.getLogger(__name__)


class IngestConfig(Section):
    """``require_images``: fail a frame whose camera image file is missing."""

    require_images: bool = True
    #: fail a frame that has no camera at all (false: LiDAR-only frames pass).
    require_cameras: bool = True
    decode_images: bool = True  # decode every image once, so a corrupt file fails here, not in a later stage


def _check_image(cam) -> None:
    """Decode a camera image and check its size against the calibration."""
    image = read_image(cam.image_path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(f"image of {cam.name} cannot be decoded (corrupt or not an image)", where=cam.image_path,
                        fix="re-copy the image, or drop the frame")
    if image.shape[1] != cam.width or image.shape[0] != cam.height:
        raise DataError(f"image of {cam.name} is {image.shape[1]}x{image.shape[0]}, the calibration says "
                        f"{cam.width}x{cam.height}", where=cam.image_path, fix="use the images the calibration belongs to")


def _read_lidar(frame, path: str) -> tuple[np.ndarray, int]:
    """``(points, dropped)`` of one LiDAR file of ``frame`` (shape and finiteness validated, errors
    naming the file); a warning counts the ``dropped`` points beyond ``frame.max_range``."""
    points, dropped = read_points(path, frame.lidar_format, frame.max_range)
    if dropped:
        log.warning("%s: frame %s: %d of %d points lie farther than %g m from the sensor and are dropped", path,
                    frame.frame_id, dropped, dropped + points.shape[0], frame.max_range)
    return points, dropped


def run_frame(ctx: FrameContext[IngestConfig]) -> pa.Table:
    frame = replace(ctx.frame, max_range=ctx.run_config.dataset.max_range)
    cfg = ctx.section
    points, dropped = _read_lidar(frame, frame.lidar_path)
    ctx.count_dropped(f"beyond {frame.max_range:g} m", "lidar points", dropped)  # the shard's total, for run and status
    for sweep in frame.sweeps:  # dataset.sweeps > 1: the past sweeps the frame accumulates, checked the same way
        _read_lidar(frame, sweep.lidar_path)
    if cfg.require_cameras and not frame.cameras:
        raise DataError("frame has no cameras", where=f"frame {frame.frame_id}",
                        fix="check the dataset's camera calibration, or set ingest.require_cameras=false")
    if cfg.require_images:
        for cam in frame.cameras:
            if not Path(cam.image_path).is_file():
                raise DataError(f"image of {cam.name} not found", where=cam.image_path,
                                fix="copy the camera images, or set ingest.require_images=false")
            if cfg.decode_images:
                _check_image(cam)
    return frames_table([frame_to_row(frame, points.shape[0], dropped)])


STAGE = Stage(name="ingest", version="5", kind="source", config_type=IngestConfig, inputs=(), schema=FRAMES,
              run_frame=run_frame, uses=("dataset",), description="frame index from the dataset adapter")

"""Headless visual QA: BEV and per-camera PNGs of GT and labels, coloured by source.

``render_bev`` and ``render_cameras`` take plain arrays; ``render_frame`` / ``render_frames``
take a :class:`~labelfactory.data.frame.Frame` and an Arrow label table (the ``viz`` command).
"""

from labelfactory.viz.bev import BevView, render_bev
from labelfactory.viz.camera import project_wireframes, render_cameras
from labelfactory.viz.colors import SOURCE_RGB, source_bgr, source_hex, source_rgb
from labelfactory.viz.frames import render_frame, render_frames, table_boxes

__all__ = [
    "BevView",
    "SOURCE_RGB",
    "project_wireframes",
    "render_bev",
    "render_cameras",
    "render_frame",
    "render_frames",
    "source_bgr",
    "source_hex",
    "source_rgb",
    "table_boxes",
]

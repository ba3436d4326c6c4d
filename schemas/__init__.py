"""Arrow schemas of every artifact: the single source of truth.

Each stage's output schema lives here, built from shared field groups so a box is spelled the
same everywhere: columns ``x, y, z, l, w, h, yaw`` (float32, field metadata states the
convention and units, see :mod:`labelfactory.geometry.boxes`) plus ``class_name`` and ``score``.
Stages attach schema metadata (stage, stage version, config hash) when they write.
"""

from __future__ import annotations

import pyarrow as pa

from labelfactory.geometry.boxes import BOX_COLUMNS, BOX_CONVENTION, BOX_FIELD_DOC

_FLOAT = pa.float32()


def field(name: str, typ: pa.DataType, doc: str, nullable: bool = False, unit: str | None = None) -> pa.Field:
    meta = {"doc": doc}
    if unit:
        meta["unit"] = unit
    return pa.field(name, typ, nullable=nullable, metadata=meta)


def box_fields(prefix: str = "") -> list[pa.Field]:
    """The 7 box columns with convention metadata; ``prefix`` e.g. ``"gt_"``."""
    out = []
    for col in BOX_COLUMNS:
        unit = "rad" if col == "yaw" else "m"
        f = field(prefix + col, _FLOAT, BOX_FIELD_DOC[col], unit=unit)
        out.append(f.with_metadata({**f.metadata, b"convention": BOX_CONVENTION.encode()}))
    return out


FRAME_KEY = [
    field("frame_id", pa.string(), "frame identifier (nuScenes sample token, KITTI index, ...)"),
]

CAMERA_STRUCT = pa.struct(
    [
        pa.field("name", pa.string()),
        pa.field("image_path", pa.string()),
        pa.field("K", pa.list_(pa.float64(), 9)),
        pa.field("lidar2cam", pa.list_(pa.float64(), 16)),
        pa.field("width", pa.int32()),
        pa.field("height", pa.int32()),
    ]
)

SWEEP_STRUCT = pa.struct(
    [
        pa.field("lidar_path", pa.string()),
        pa.field("timestamp", pa.int64()),
        pa.field("sweep2lidar", pa.list_(pa.float64(), 16)),
    ]
)

GT_STRUCT = pa.struct(
    [
        pa.field("gt_id", pa.string()),
        pa.field("class_name", pa.string()),
        *[pa.field(c, _FLOAT) for c in BOX_COLUMNS],
        pa.field("num_points", pa.int32()),
        pa.field("vx", _FLOAT),
        pa.field("vy", _FLOAT),
        pa.field("attribute", pa.string(), metadata={
            "doc": "nuScenes attribute name (vehicle.parked, pedestrian.moving, ...); '' when the dataset has none "
                   "for the box (devkit convention: such a box is left out of the attribute error)"}),
    ]
)

#: ingest: one row per frame. Sensor data is referenced by path, never copied.
FRAMES = pa.schema(
    [
        *FRAME_KEY,
        field("scene_id", pa.string(), "scene / sequence identifier"),
        field("timestamp", pa.int64(), "lidar timestamp", unit="us"),
        field("dataset", pa.string(), "adapter that produced the frame"),
        field("lidar_path", pa.string(), "absolute path of the LiDAR sweep"),
        field("lidar_format", pa.string(), "point file format (labelfactory.data.frame.POINT_FORMATS)"),
        field("num_points", pa.int64(), "points in the sweep"),
        field("points_dropped", pa.int64(), "points of the LiDAR file farther than max_range from the sensor: "
              "corrupt returns, dropped when read (num_points counts the rest)"),
        field("max_range", pa.float64(), "dataset.max_range: every reader drops the points farther from the sensor",
              unit="m"),
        field("lidar2ego", pa.list_(pa.float64(), 16), "4x4 row-major lidar->ego transform"),
        field("ego2global", pa.list_(pa.float64(), 16), "4x4 row-major ego->global transform"),
        field("cameras", pa.list_(CAMERA_STRUCT), "cameras: K 3x3 row-major pixels, lidar2cam 4x4 row-major (OpenCV camera frame)"),
        field("gt", pa.list_(GT_STRUCT), "ground-truth boxes in the box convention: " + BOX_CONVENTION),
        field("nsweeps", pa.int32(), "dataset.sweeps: LiDAR clouds the frame's points accumulate (1 = this sweep alone)"),
        field("sweeps", pa.list_(SWEEP_STRUCT), "past sweeps accumulated into the frame, newest first (at most "
              "nsweeps - 1): lidar_path, timestamp us, sweep2lidar 4x4 row-major sweep sensor -> this frame's lidar"),
    ]
)

#: detect2d: one row per 2D detection.
DETECTIONS_2D = pa.schema(
    [
        field("det_id", pa.string(), "unique detection id '<frame>:<camera>:<k>'"),
        *FRAME_KEY,
        field("camera", pa.string(), "camera name"),
        field("x1", _FLOAT, "left", unit="px"),
        field("y1", _FLOAT, "top", unit="px"),
        field("x2", _FLOAT, "right", unit="px"),
        field("y2", _FLOAT, "bottom", unit="px"),
        field("class_name", pa.string(), "detection class"),
        field("score", _FLOAT, "detector confidence in [0, 1]"),
        field("detector", pa.string(), "backend name (hf:<model>, file, simulated)"),
        field("detector_version", pa.string(), "backend version / model revision"),
    ]
)

#: gbs / discovery: one row per 3D proposal.
PROPOSALS = pa.schema(
    [
        field("proposal_id", pa.string(), "unique proposal id"),
        *FRAME_KEY,
        field("det_id", pa.string(), "source 2D detection id ('' for class-agnostic discovery without one)"),
        field("camera", pa.string(), "camera of the source detection"),
        field("class_name", pa.string(), "class of the source detection"),
        *box_fields(),
        field("score", _FLOAT, "proposal score in [0, 1] (combined 2D + geometric)"),
        field("score_2d", _FLOAT, "score of the source 2D detection"),
        field("score_geo", _FLOAT, "geometric fit score (density + projected IoU)"),
        field("num_points", pa.int32(), "LiDAR points inside the box"),
        field("method", pa.string(), "gbs:fnp, gbs:default, discovery"),
    ]
)

#: match: one row per (seen-class GT, 2D detection) pair found by the Hungarian assignment.
MATCHES = pa.schema(
    [
        *FRAME_KEY,
        field("gt_id", pa.string(), "matched seen-class GT box id"),
        field("det_id", pa.string(), "matched 2D detection id"),
        field("proposal_id", pa.string(), "GBS proposal lifted from that detection ('' if none)", nullable=True),
        field("camera", pa.string(), "camera the pair was matched in"),
        field("class_name", pa.string(), "class shared by GT and detection"),
        field("iou", _FLOAT, "2D IoU of the projected GT rect and the detection box"),
    ]
)

#: Generic labelled boxes (label pool, predictions): one row per box.
LABELS = pa.schema(
    [
        field("label_id", pa.string(), "unique id"),
        *FRAME_KEY,
        field("class_name", pa.string(), "detection class"),
        *box_fields(),
        field("score", _FLOAT, "confidence in [0, 1]; 1 for GT"),
        field("source", pa.string(), "gt, gbs, local, global, discovery, student, ..."),
        field("vx", _FLOAT, "velocity x in the lidar frame (NaN when unknown)", nullable=True, unit="m/s"),
        field("vy", _FLOAT, "velocity y in the lidar frame (NaN when unknown)", nullable=True, unit="m/s"),
        field("parents", pa.list_(pa.string()), "ids of the rows this one came from"),
    ]
)

#: track: the final label pool, the fused pool refined over whole scenes; one row per box.
TRACKED_LABELS = pa.schema(
    [
        *LABELS,
        field("track_id", pa.string(), "track of the row, '<scene>:<k>' ('' for seen GT and frames without a sequence)"),
        field("track_changed", pa.list_(pa.string()), "fields the track changed: size, yaw, center, velocity, score, "
              "class; 'added' for a box the track interpolated into a gap frame (source 'track')"),
    ]
)

#: teacher_heatmaps: one row per heatmap proposal of the frozen teacher (the HPD targets).
HEATMAP_PROPOSALS = pa.schema(
    [
        *FRAME_KEY,
        field("x", _FLOAT, "BEV centre x of the peak cell in the lidar frame", unit="m"),
        field("y", _FLOAT, "BEV centre y of the peak cell in the lidar frame", unit="m"),
        field("class_name", pa.string(), "class of the heatmap peak"),
        field("score", _FLOAT, "peak confidence in [0, 1] (= probs[class])"),
        field("probs", pa.list_(_FLOAT), "per-class probabilities at the peak cell, one per class of the run's "
              "vocabulary, in its order (length = vocabulary size: 10 for nuscenes)"),
    ]
)

#: _failures.parquet: frames that failed in a stage.
FAILURES = pa.schema(
    [
        field("stage", pa.string(), "stage name"),
        field("shard", pa.string(), "shard name"),
        field("frame_id", pa.string(), "failed frame ('' when the whole shard failed)"),
        field("error", pa.string(), "exception type"),
        field("message", pa.string(), "error message with the file and the fix"),
        field("time", pa.string(), "UTC ISO time"),
    ]
)

#: Registry of named schemas; stages refer to these by name.
SCHEMAS: dict[str, pa.Schema] = {
    "frames": FRAMES,
    "detections_2d": DETECTIONS_2D,
    "proposals": PROPOSALS,
    "matches": MATCHES,
    "labels": LABELS,
    "tracked_labels": TRACKED_LABELS,
    "heatmap_proposals": HEATMAP_PROPOSALS,
    "failures": FAILURES,
}


def empty_table(schema: pa.Schema) -> pa.Table:
    return schema.empty_table()

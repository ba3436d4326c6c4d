"""Arrow tables <-> :class:`~labelfactory.boxes.Boxes`: one codec per box schema.

:func:`box_array` is the one place where the seven box columns become an ``(N, 7)`` float64
array (box convention of :mod:`labelfactory.geometry.boxes`). A :class:`BoxCodec` maps each
non-box column of its schema to a named :class:`Boxes` field:

* ``PROPOSALS_CODEC`` (``schemas.PROPOSALS``), ``LABELS_CODEC`` (``schemas.LABELS``),
  ``GT_CODEC`` (``GT_ROWS``: the frames' nested ``gt`` lists flattened, one row per GT box with its
  ``frame_id``, as :func:`labelfactory.data.rows.gt_table` writes them).
* Decoded dtypes: strings and lists -> (N,) object (a null stays ``None``); float columns ->
  float64 (a null reads as NaN, the schemas' "unknown"); integer columns -> int64 (a null is an
  error naming the column); ``vx, vy`` -> ``velocity`` (N, 2) float64.
* Encoding casts to the schema's types (float32 box columns: float64 values that are not float32
  round to nearest). ``table -> Boxes -> table`` is the identity except that a null float comes
  back as NaN; ``Boxes -> table -> Boxes`` is the identity for float32-representable values.

``HEATMAP_PROPOSALS`` rows carry BEV peaks, not boxes: :func:`heatmap_proposals_table` /
:func:`heatmap_proposals_from_table` convert them to the plain arrays of
:class:`labelfactory.models.hpd.HeatmapProposals`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.boxes import Boxes, object_array
from labelfactory.classes import CLASSES
from labelfactory.errors import SchemaError
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.schemas import FRAMES, HEATMAP_PROPOSALS, LABELS, PROPOSALS

#: The frames' GT flattened: one row per GT box (``frame_id`` + the fields of ``GT_STRUCT``).
GT_ROWS = pa.schema([FRAMES.field("frame_id"), *FRAMES.field("gt").type.value_type])

VELOCITY_COLUMNS = ("vx", "vy")


def box_array(tbl: pa.Table, prefix: str = "") -> np.ndarray:
    """The ``(N, 7)`` float64 boxes of columns ``prefix + x, y, z, l, w, h, yaw`` of ``tbl``."""
    cols = [tbl.column(prefix + c).to_numpy(zero_copy_only=False).astype(np.float64) for c in BOX_COLUMNS]
    return np.stack(cols, axis=1).reshape(-1, len(BOX_COLUMNS))


def _decode(col: pa.ChunkedArray, typ: pa.DataType, name: str, where: str) -> np.ndarray:
    if pa.types.is_floating(typ):
        return col.to_numpy(zero_copy_only=False).astype(np.float64)
    if pa.types.is_integer(typ):
        if col.null_count:
            raise SchemaError(f"integer column {name!r} has {col.null_count} nulls", where=where,
                              fix=f"write a count for every row of {name!r}")
        return col.to_numpy(zero_copy_only=False).astype(np.int64)
    return object_array(col.to_pylist())


def _encode(values: np.ndarray, typ: pa.DataType) -> pa.Array:
    if pa.types.is_floating(typ) or pa.types.is_integer(typ):
        return pa.array(np.asarray(values).astype(typ.to_pandas_dtype()), type=typ)
    if pa.types.is_list(typ):
        return pa.array([None if v is None else list(v) for v in values], type=typ)
    return pa.array([None if v is None else str(v) for v in values], type=typ)


@dataclass(frozen=True)
class BoxCodec:
    """Rows of ``schema`` <-> :class:`Boxes`. ``fields``: column -> field name for every column
    but the box columns and ``vx, vy`` (the ``velocity`` field, when the schema has them)."""

    name: str
    schema: pa.Schema
    fields: dict[str, str]

    @property
    def has_velocity(self) -> bool:
        return all(c in self.schema.names for c in VELOCITY_COLUMNS)

    def check(self, tbl: pa.Table, where: str) -> None:
        missing = [c for c in self.schema.names if c not in tbl.column_names]
        if missing:
            raise SchemaError(f"table misses {self.name} columns {missing} (has {tbl.column_names})", where=where,
                              fix=f"pass {self.name} rows (columns {', '.join(self.schema.names)})")

    def decode(self, tbl: pa.Table, where: str = "", **constants) -> Boxes:
        """``tbl`` as :class:`Boxes`; ``constants`` add fields of one value per row (e.g. ``sources="gbs"``)."""
        where = where or f"{self.name} table"
        self.check(tbl, where)
        fields = {f: _decode(tbl.column(c), self.schema.field(c).type, c, where) for c, f in self.fields.items()}
        if self.has_velocity:
            fields["velocity"] = np.stack([_decode(tbl.column(c), self.schema.field(c).type, c, where)
                                           for c in VELOCITY_COLUMNS], axis=1).reshape(-1, 2)
        fields.update({k: object_array([v] * tbl.num_rows) for k, v in constants.items()})
        return Boxes(box_array(tbl), **fields)

    def encode(self, boxes: Boxes, **constants) -> pa.Table:
        """Rows of ``schema`` from ``boxes``; a column whose field ``boxes`` lacks takes its value from
        ``constants`` (one value for every row, e.g. ``frame_ids="f0"``). Fields the schema has no
        column for are not written."""
        n = len(boxes)
        arrays = {}
        for name in self.schema.names:
            typ = self.schema.field(name).type
            if name in BOX_COLUMNS:
                arrays[name] = _encode(boxes.boxes[:, BOX_COLUMNS.index(name)], typ)
            elif name in VELOCITY_COLUMNS and self.has_velocity:
                vel = boxes.velocity if boxes.has("velocity") else np.full((n, 2), np.nan)
                arrays[name] = _encode(vel[:, VELOCITY_COLUMNS.index(name)], typ)
            else:
                arrays[name] = _encode(self._values(boxes, self.fields[name], constants, n), typ)
        return pa.table(arrays, schema=self.schema)

    def _values(self, boxes: Boxes, field: str, constants: dict, n: int) -> np.ndarray:
        if boxes.has(field):
            return boxes.fields[field]
        if field in constants:
            return object_array([constants[field]] * n)
        raise ValueError(f"{self.name} rows need the field {field!r}: add it to the boxes or pass {field}=<value>")


PROPOSALS_CODEC = BoxCodec("proposals", PROPOSALS, {
    "proposal_id": "ids", "frame_id": "frame_ids", "det_id": "det_ids", "camera": "cameras", "class_name": "classes",
    "score": "scores", "score_2d": "scores_2d", "score_geo": "scores_geo", "num_points": "num_points",
    "method": "methods",
})
LABELS_CODEC = BoxCodec("labels", LABELS, {
    "label_id": "ids", "frame_id": "frame_ids", "class_name": "classes", "score": "scores", "source": "sources",
    "parents": "parents",
})
GT_CODEC = BoxCodec("gt_rows", GT_ROWS, {
    "frame_id": "frame_ids", "gt_id": "ids", "class_name": "classes", "num_points": "num_points",
    "attribute": "attributes",
})

#: Codecs by schema name.
CODECS: dict[str, BoxCodec] = {c.name: c for c in (PROPOSALS_CODEC, LABELS_CODEC, GT_CODEC)}


def read_boxes(tbl: pa.Table, source: str = "", where: str = "") -> Boxes:
    """A ``proposals`` or a ``labels`` table (told apart by its id column) as :class:`Boxes` with at
    least ``ids``, ``classes``, ``scores`` and ``sources`` (labels: the ``source`` column;
    proposals: ``source`` for every row)."""
    if "label_id" in tbl.column_names:
        return LABELS_CODEC.decode(tbl, where)
    if "proposal_id" in tbl.column_names:
        return PROPOSALS_CODEC.decode(tbl, where, sources=source)
    raise SchemaError(f"table has neither proposal_id nor label_id (has {tbl.column_names})",
                      where=where or "box table", fix="pass rows of schemas.PROPOSALS or schemas.LABELS")


def labels_table(frame_id: str, boxes: np.ndarray, classes: Sequence[str], scores: np.ndarray, source: str,
                 ids: Sequence[str], parents: Sequence[Sequence[str]], velocity: np.ndarray | None = None) -> pa.Table:
    """Rows of ``schemas.LABELS``: ``boxes`` (N, 7), ``scores`` (N,) clipped to [0, 1], ``velocity``
    (N, 2) m/s or None (NaN)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = b.shape[0]
    vel = np.full((n, 2), np.nan) if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(n, 2)
    rows = Boxes(b, ids=object_array(list(ids)), classes=object_array([str(c) for c in classes]),
                 scores=np.clip(np.asarray(scores, dtype=np.float64), 0.0, 1.0), velocity=vel,
                 parents=object_array([list(p) for p in parents]))
    return LABELS_CODEC.encode(rows, frame_ids=frame_id, sources=source)


# --------------------------------------------------------------------------- heatmap proposals


def heatmap_proposals_table(frame_id: str, centers: np.ndarray, probs: np.ndarray, labels: np.ndarray,
                            scores: np.ndarray, classes: Sequence[str] = CLASSES) -> pa.Table:
    """Rows of ``schemas.HEATMAP_PROPOSALS``: ``centers`` (K, 2) m, ``probs`` (K, C) over the
    vocabulary ``classes`` (C names, in order; nuScenes' by default), ``labels`` (K,) class
    indices, ``scores`` (K,)."""
    k = int(len(labels))
    centers = np.asarray(centers).reshape(k, 2)
    probs = np.asarray(probs).reshape(k, len(classes))
    offsets = pa.array(np.arange(k + 1, dtype=np.int32) * len(classes))
    return pa.table({
        "frame_id": [frame_id] * k,
        "x": centers[:, 0].astype(np.float32),
        "y": centers[:, 1].astype(np.float32),
        "class_name": [classes[i] for i in labels],
        "score": np.asarray(scores).astype(np.float32),
        "probs": pa.ListArray.from_arrays(offsets, pa.array(probs.reshape(-1).astype(np.float32))),
    }, schema=HEATMAP_PROPOSALS)


def heatmap_proposals_from_table(tbl: pa.Table, where: str = "", classes: Sequence[str] = CLASSES) -> dict[str, np.ndarray]:
    """One frame's ``HEATMAP_PROPOSALS`` rows -> ``centers`` (K, 2), ``probs`` (K, C), ``scores`` (K,)
    float32 and ``labels`` (K,) int64 (the keywords of ``HeatmapProposals.from_numpy``); ``classes``:
    the vocabulary's C names in order (nuScenes' by default). A row whose ``probs`` length is not C
    or whose class is not in ``classes`` is an error."""
    missing = [c for c in HEATMAP_PROPOSALS.names if c not in tbl.column_names]
    if missing:
        raise SchemaError(f"table misses heatmap_proposals columns {missing} (has {tbl.column_names})",
                          where=where or "heatmap proposals", fix="pass rows of schemas.HEATMAP_PROPOSALS")
    n = tbl.num_rows

    def column(name: str) -> np.ndarray:
        return np.array(tbl.column(name).to_numpy(zero_copy_only=False), dtype=np.float32).reshape(n)

    probs_col = tbl.column("probs").combine_chunks()
    probs = np.array(probs_col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
    index = {c: i for i, c in enumerate(classes)}
    names = tbl.column("class_name").to_pylist()
    unknown = sorted({c for c in names if c not in index})
    lengths = set(pc.list_value_length(probs_col).to_pylist()) if n else set()
    if unknown or lengths - {len(classes)}:
        raise SchemaError(f"heatmap proposals of another vocabulary (classes {unknown[:5]}, probs lengths "
                          f"{sorted(lengths)}) than the run's {len(classes)} classes", where=where or "heatmap proposals",
                          fix="rerun teacher and teacher_heatmaps with the run's classes.vocabulary")
    labels = np.array([index[c] for c in names], dtype=np.int64)
    return {"centers": np.stack([column("x"), column("y")], axis=1), "probs": probs.reshape(n, len(classes)),
            "labels": labels, "scores": column("score")}

"""labelfactory.schemas.codecs: every box schema round-trips through Boxes (rows, empty tables, nulls)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.boxes import Boxes, object_array
from labelfactory.classes import CLASSES
from labelfactory.data.rows import frame_to_row, frames_table, gt_table
from labelfactory.errors import SchemaError
from labelfactory.schemas import HEATMAP_PROPOSALS, LABELS, PROPOSALS
from labelfactory.schemas.codecs import (
    GT_CODEC, GT_ROWS, LABELS_CODEC, PROPOSALS_CODEC, box_array, heatmap_proposals_from_table, heatmap_proposals_table,
    labels_table, read_boxes,
)
from tests.stages.helpers import frame
from tests.tables import tables_equal

BOX_ROWS = [[1.5, -2.25, 0.5, 4.0, 2.0, 1.5, 0.125], [-10.0, 3.0, -0.75, 0.5, 0.5, 1.75, -3.0]]


def _box_cols(i: int) -> dict:
    return dict(zip(("x", "y", "z", "l", "w", "h", "yaw"), BOX_ROWS[i]))


def proposals() -> pa.Table:
    rows = [{"proposal_id": f"f0:p{i}", "frame_id": "f0", "det_id": f"f0:CAM:{i}", "camera": "CAM", "class_name": c,
             **_box_cols(i), "score": s, "score_2d": 0.5, "score_geo": 0.25, "num_points": 7 * i, "method": "gbs:fnp"}
            for i, (c, s) in enumerate([("truck", 0.75), ("bus", 0.375)])]
    return pa.Table.from_pylist(rows, schema=PROPOSALS)


def labels(nulls: bool = False) -> pa.Table:
    rows = [{"label_id": f"l{i}", "frame_id": "f0", "class_name": "car", **_box_cols(i), "score": 0.5, "source": "local",
             "vx": None if nulls else 1.5, "vy": float("nan"), "parents": [f"p{i}", "q"][: i + 1]} for i in range(2)]
    return pa.Table.from_pylist(rows, schema=LABELS)


def gt_rows(nulls: bool = False) -> pa.Table:
    rows = [{"frame_id": "f0", "gt_id": None if nulls else f"g{i}", "class_name": "car", **_box_cols(i), "num_points": 3,
             "vx": 0.5, "vy": -0.5} for i in range(2)]
    return pa.Table.from_pylist(rows, schema=GT_ROWS)


CASES = [(PROPOSALS_CODEC, proposals), (LABELS_CODEC, labels), (GT_CODEC, gt_rows)]


@pytest.mark.parametrize("codec, make", CASES, ids=[c.name for c, _ in CASES])
def test_table_boxes_table_is_the_identity(codec, make):
    tbl = make()
    b = codec.decode(tbl)
    np.testing.assert_array_equal(b.boxes, np.asarray(BOX_ROWS))
    assert b.boxes.dtype == np.float64 and b.classes.dtype == object
    back = codec.encode(b)
    assert back.schema.equals(codec.schema, check_metadata=True) and tables_equal(back, tbl)
    empty = codec.decode(codec.schema.empty_table())
    assert len(empty) == 0 and empty.boxes.shape == (0, 7) and empty.fields.keys() == b.fields.keys()
    assert all(v.dtype == b.fields[k].dtype for k, v in empty.fields.items())
    assert codec.encode(empty).equals(codec.schema.empty_table())


@pytest.mark.parametrize("codec, make", CASES, ids=[c.name for c, _ in CASES])
def test_boxes_table_boxes_is_the_identity(codec, make):
    b = codec.decode(make())
    assert codec.decode(codec.encode(b)).equals(b)
    one = b[np.array([False, True])]
    assert codec.decode(codec.encode(one)).equals(one)


def test_null_fields_decode_as_nan_or_none():
    lab = LABELS_CODEC.decode(labels(nulls=True))
    assert np.isnan(lab.velocity).all() and lab.velocity.dtype == np.float64
    assert lab.parents.tolist() == [["p0"], ["p1", "q"]]
    again = LABELS_CODEC.encode(lab)
    assert again.column("vx").null_count == 0 and np.isnan(again.column("vx").to_numpy()).all()  # NaN: unknown
    gt = GT_CODEC.decode(gt_rows(nulls=True))
    assert gt.ids.tolist() == [None, None]
    assert GT_CODEC.encode(gt).column("gt_id").null_count == 2  # string nulls come back as nulls


def test_encode_fills_constants_and_names_missing_fields():
    b = Boxes(np.asarray(BOX_ROWS), ids=np.array(["a", "b"], object), classes=np.array(["car", "bus"], object),
              scores=np.array([0.5, 1.0]), parents=object_array([[], []]))
    tbl = LABELS_CODEC.encode(b, frame_ids="f9", sources="gt")
    assert tbl["frame_id"].to_pylist() == ["f9", "f9"] and tbl["source"].to_pylist() == ["gt", "gt"]
    assert np.isnan(tbl["vx"].to_numpy()).all()  # no velocity field: unknown
    with pytest.raises(ValueError, match="frame_ids"):
        LABELS_CODEC.encode(b, sources="gt")


def test_decode_names_the_missing_columns():
    with pytest.raises(SchemaError, match="score_geo"):
        PROPOSALS_CODEC.decode(proposals().drop_columns(["score_geo"]), where="gbs shard")
    nulls = gt_rows().set_column(GT_ROWS.get_field_index("num_points"), GT_ROWS.field("num_points"),
                                 pa.array([None, 3], pa.int32()))
    with pytest.raises(SchemaError, match="num_points"):
        GT_CODEC.decode(nulls)
    with pytest.raises(SchemaError, match="proposal_id nor label_id"):
        read_boxes(pa.table({"x": [1.0]}))


def test_read_boxes_tells_proposals_from_labels():
    p = read_boxes(proposals(), source="gbs")
    assert p.sources.tolist() == ["gbs", "gbs"] and p.ids.tolist() == ["f0:p0", "f0:p1"]
    np.testing.assert_array_equal(p.scores, [0.75, 0.375])
    lab = read_boxes(labels(), source="ignored")
    assert lab.sources.tolist() == ["local", "local"] and lab.ids.tolist() == ["l0", "l1"]


def test_gt_rows_of_a_frames_table_decode_like_the_frame():
    fr = frame([[10, 0, 0, 4, 2, 1.5, 0], [20, 1, 0, 7, 2.5, 3, 0.5]], ["car", "truck"])
    fr = replace(fr, gt=replace(fr.gt, attributes=["vehicle.parked", ""]))
    gt = GT_CODEC.decode(gt_table(frames_table([frame_to_row(fr, 100)])))
    np.testing.assert_array_equal(gt.boxes, fr.gt.boxes)
    assert gt.ids.tolist() == fr.gt.ids.tolist() and gt.classes.tolist() == fr.gt.classes.tolist()
    assert gt.attributes.tolist() == fr.gt.attributes.tolist() == ["vehicle.parked", ""]
    np.testing.assert_array_equal(box_array(gt_table(frames_table([frame_to_row(fr, 100)]))), fr.gt.boxes)


def test_labels_table_follows_the_schema():
    tbl = labels_table("f0", np.array([[1, 2, 0, 4, 2, 1.5, 0.1]]), ["truck"], np.array([1.2]), "local", ["local:p0"], [["p0"]])
    assert tbl.schema.equals(LABELS)
    row = tbl.to_pylist()[0]
    assert row["score"] == 1.0 and row["parents"] == ["p0"] and row["source"] == "local" and np.isnan(row["vx"])
    empty = labels_table("f0", np.zeros((0, 7)), [], np.zeros(0), "global", [], [])
    assert empty.num_rows == 0 and empty.schema.equals(LABELS)
    assert read_boxes(pa.concat_tables([tbl, empty])).ids.tolist() == ["local:p0"]


def test_heatmap_proposals_round_trip():
    rng = np.random.default_rng(0)
    probs = rng.uniform(0, 1, (5, len(CLASSES))).astype(np.float32)
    centers = rng.uniform(-10, 10, (5, 2)).astype(np.float32)
    tbl = heatmap_proposals_table("f0", centers, probs, probs.argmax(axis=1), probs.max(axis=1))
    assert tbl.schema.equals(HEATMAP_PROPOSALS)
    back = heatmap_proposals_from_table(tbl)
    np.testing.assert_array_equal(back["centers"], centers)
    np.testing.assert_array_equal(back["probs"], probs)
    np.testing.assert_array_equal(back["labels"], probs.argmax(axis=1))
    again = heatmap_proposals_table("f0", **back)
    assert again.equals(tbl)
    empty = heatmap_proposals_from_table(HEATMAP_PROPOSALS.empty_table())
    assert empty["centers"].shape == (0, 2) and empty["probs"].shape == (0, len(CLASSES))
    assert heatmap_proposals_table("f0", **empty).equals(HEATMAP_PROPOSALS.empty_table())
    with pytest.raises(SchemaError, match="probs"):
        heatmap_proposals_from_table(tbl.drop_columns(["probs"]))

"""labelfactory.boxes.Boxes: one record, fields by name, selection and concatenation keep every row field."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from labelfactory.boxes import Boxes, object_array
from labelfactory.models.detections import Detections


def _boxes(n: int, offset: float = 0.0) -> Boxes:
    b = np.tile([1.0, 2, 0, 4, 2, 1.5, 0.1], (n, 1)) + offset + np.arange(n)[:, None]
    return Boxes(b, scores=np.linspace(0.1, 0.9, n), classes=object_array([f"c{i}" for i in range(n)]),
                 parents=object_array([[f"p{i}"] * i for i in range(n)]), velocity=np.full((n, 2), np.nan))


def test_selection_by_mask_index_and_slice_keeps_fields_aligned():
    b = _boxes(4)
    for index in (np.array([True, False, True, False]), np.array([2, 0]), slice(1, 3)):
        s = b[index]
        np.testing.assert_array_equal(s.boxes, b.boxes[index])
        assert s.classes.tolist() == b.classes[index].tolist() and s.parents.tolist() == b.parents[index].tolist()
        np.testing.assert_array_equal(s.scores, b.scores[index])
    assert len(b[np.zeros(4, bool)]) == 0 and b[np.zeros(4, bool)].boxes.shape == (0, 7)
    assert b.select(np.array([3])).parents.tolist() == [["p3"] * 3]


def test_cat_keeps_order_and_list_fields_and_rejects_other_fields():
    a, c = _boxes(2), _boxes(3, offset=10)
    both = Boxes.cat([a, c])
    assert len(both) == 5 and both.classes.tolist() == ["c0", "c1", "c0", "c1", "c2"]
    assert both.parents.tolist() == [[], ["p1"], [], ["p1"], ["p2", "p2"]]
    np.testing.assert_array_equal(both.boxes, np.concatenate([a.boxes, c.boxes]))
    assert Boxes.cat([a[np.zeros(2, bool)], a]).equals(a)
    with pytest.raises(ValueError):
        Boxes.cat([a, Boxes(c.boxes, scores=c.scores)])
    with pytest.raises(ValueError):
        Boxes.cat([])


def test_contract_checks_and_equality():
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        Boxes(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="scores"):
        Boxes(np.zeros((2, 7)), scores=np.zeros(3))
    with pytest.raises(AttributeError, match="no field 'ids'"):
        _boxes(2).ids
    with pytest.raises(AttributeError):
        _boxes(2).scores = np.zeros(2)
    empty = Boxes.empty(classes=object, scores=np.float64)
    assert len(empty) == 0 and empty.boxes.dtype == np.float64 and empty.classes.dtype == object
    b = _boxes(3)
    assert b.equals(_boxes(3)) and not b.equals(_boxes(3, offset=1)) and not b.equals(b.with_fields(extra=np.zeros(3)))
    assert not b.equals(b.with_fields(scores=b.scores.astype(np.float32)))  # dtypes matter


def test_typed_views_keep_their_type_through_selection_cat_and_pickle():
    det = Detections(np.zeros((3, 7)) + 1, np.array([0.9, 0.5, 0.1], np.float32), np.array([0, 1, 0]),
                     np.zeros((3, 10), np.float32), np.full((3, 2), np.nan))
    sub = det[det.scores > 0.3]
    assert type(sub) is Detections and sub.class_names == ["car", "truck"]
    assert type(Detections.cat([det, sub])) is Detections and len(Detections.cat([det, sub])) == 5
    back = pickle.loads(pickle.dumps(det))
    assert type(back) is Detections and back.equals(det)
    assert len(Detections.empty()) == 0 and Detections.empty().class_probs.shape == (0, 10)

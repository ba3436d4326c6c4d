"""One record for a set of 3D boxes and their per-row fields (the detectron2 ``Instances`` idea).

A :class:`Boxes` holds ``boxes`` (N, 7) float64 in the box convention of
:mod:`labelfactory.geometry.boxes` (lidar frame ``x, y, z, l, w, h, yaw``, metres / radians, ``z``
at the box centre) and any number of named per-row fields, each an array whose first axis has
length N. Fields are read as attributes (``b.scores``) or by name (``b.fields["scores"]``).

Field names used across the package (a set uses those it needs):

* ``classes`` (N,) object: detection-class names; ``labels`` (N,) int64: indices into
  :data:`labelfactory.classes.CLASSES`
* ``scores`` (N,) in [0, 1]; ``class_probs`` (N, C) float32
* ``ids`` (N,) object: row ids (``proposal_id``, ``label_id``, ``gt_id``); ``parents`` (N,) object:
  lists of the ids a row came from; ``sources`` (N,) object (``gt``, ``gbs``, ``local``, ...)
* ``velocity`` (N, 2) m/s in the lidar frame (NaN when unknown); ``num_points`` (N,) int

Selection (``b[mask]``, ``b[index_array]``, ``b[slice]``) and :meth:`Boxes.cat` keep every field
and the row order. Typed views (e.g. :class:`labelfactory.models.detections.Detections`) subclass
:class:`Boxes` with a positional constructor; selection and concatenation return the same type.
The Arrow codecs of each box schema live in :mod:`labelfactory.schemas.codecs`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from labelfactory.geometry.boxes import BOX_DIM


class Boxes:
    """``boxes`` (N, 7) float64 plus per-row ``fields`` (each of first-axis length N)."""

    __slots__ = ("boxes", "fields")

    def __init__(self, boxes: np.ndarray, **fields: np.ndarray):
        b = np.asarray(boxes, dtype=np.float64)
        if b.size == 0:
            b = b.reshape(0, BOX_DIM)
        if b.ndim != 2 or b.shape[1] != BOX_DIM:
            raise ValueError(f"boxes must have shape (N, {BOX_DIM}) [x, y, z, l, w, h, yaw], got {b.shape}")
        for name, value in fields.items():
            if len(value) != b.shape[0]:
                raise ValueError(f"field {name!r} has {len(value)} rows for {b.shape[0]} boxes")
        object.__setattr__(self, "boxes", b)
        object.__setattr__(self, "fields", dict(fields))

    @classmethod
    def empty(cls, **fields) -> "Boxes":
        """No rows; ``fields``: name -> dtype of an empty (0,) field (e.g. ``classes=object``)."""
        return Boxes(np.zeros((0, BOX_DIM)), **{k: np.zeros(0, dtype=v) for k, v in fields.items()})

    @classmethod
    def _build(cls, boxes: np.ndarray, fields: dict[str, np.ndarray]) -> "Boxes":
        """An instance of ``cls`` from already checked parts (bypasses a subclass's constructor)."""
        out = object.__new__(cls)
        object.__setattr__(out, "boxes", boxes)
        object.__setattr__(out, "fields", fields)
        return out

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            return object.__getattribute__(self, "fields")[name]
        except KeyError:
            raise AttributeError(f"{type(self).__name__} has no field {name!r} "
                                 f"(has {sorted(object.__getattribute__(self, 'fields'))})") from None

    def __setattr__(self, name: str, value) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable; build a new one with with_fields()")

    def __reduce__(self):
        return _rebuild, (type(self), self.boxes, self.fields)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def __getitem__(self, index) -> "Boxes":
        """Rows selected by a boolean mask (N,), an integer index array or a slice (an int: that one
        row, as a set of one)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return type(self)._build(self.boxes[index], {k: v[index] for k, v in self.fields.items()})

    def select(self, index) -> "Boxes":
        """Same as ``self[index]``."""
        return self[index]

    def has(self, name: str) -> bool:
        return name in self.fields

    def with_fields(self, **fields: np.ndarray) -> "Boxes":
        """A plain :class:`Boxes` with these fields added or replaced."""
        return Boxes(self.boxes, **{**self.fields, **fields})

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={len(self)}, fields={sorted(self.fields)})"

    def equals(self, other: "Boxes") -> bool:
        """Same boxes and fields: same names, dtypes, shapes and values (NaN equals NaN)."""
        if self.fields.keys() != other.fields.keys():
            return False
        pairs = [(self.boxes, other.boxes)] + [(v, other.fields[k]) for k, v in self.fields.items()]
        return all(_same(a, b) for a, b in pairs)

    @classmethod
    def cat(cls, parts: Sequence["Boxes"]) -> "Boxes":
        """Rows of ``parts`` in order; every part must have the same field names."""
        if not parts:
            raise ValueError("Boxes.cat needs at least one part (use an empty Boxes for none)")
        names = list(parts[0].fields)
        for p in parts[1:]:
            if list(p.fields) != names:
                raise ValueError(f"cannot concatenate boxes with fields {list(p.fields)} and {names}")
        fields = {k: _concat([p.fields[k] for p in parts]) for k in names}
        return type(parts[0])._build(np.concatenate([p.boxes for p in parts]), fields)


def _rebuild(cls: type, boxes: np.ndarray, fields: dict[str, np.ndarray]) -> Boxes:
    return cls._build(boxes, fields)


def _concat(arrays: list[np.ndarray]) -> np.ndarray:
    if arrays[0].dtype == object and arrays[0].ndim == 1:  # rows may be lists (parents): no broadcasting
        return object_array([x for a in arrays for x in a])
    return np.concatenate(arrays)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a, b, equal_nan=True))
    return all(_eq(x, y) for x, y in zip(a.reshape(-1).tolist(), b.reshape(-1).tolist())) if a.dtype == object \
        else bool(np.array_equal(a, b))


def _eq(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y):
        return True
    return x == y


def object_array(values: Sequence) -> np.ndarray:
    """(N,) object array of ``values`` (lists stay list elements, never a 2-D array)."""
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        out[i] = v
    return out

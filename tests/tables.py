"""Table comparison for tests: NaN-aware (NaN == NaN), nested values included."""

from __future__ import annotations

import math

import pyarrow as pa


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def tables_equal(a: pa.Table, b: pa.Table, drop: tuple[str, ...] = ()) -> bool:
    """Same columns and same values row by row (NaN equals NaN)."""
    a = a.drop_columns([c for c in drop if c in a.column_names])
    b = b.drop_columns([c for c in drop if c in b.column_names])
    return a.column_names == b.column_names and a.num_rows == b.num_rows and _same(a.to_pylist(), b.to_pylist())

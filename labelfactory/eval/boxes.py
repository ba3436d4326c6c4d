"""``EvalBoxes``: the columnar box container of the evaluation (devkit ``EvalBoxes`` of ``DetectionBox``).

One instance holds N boxes of many samples (frames) as numpy columns; GT and predictions use
the same type. The fields are the devkit's, in the devkit's conventions:

=================== ========== ============================================================
field               shape      meaning
=================== ========== ============================================================
``sample``          (N,) str   sample / frame id (nuScenes sample token)
``name``            (N,) str   detection class, one of :data:`labelfactory.classes.CLASSES`
``translation``     (N, 3)     box centre, metres, in the evaluation frame (global for nuScenes)
``size``            (N, 3)     **(w, l, h)** metres, devkit order (``l`` along the heading)
``yaw``             (N,)       heading about +z, radians (devkit ``quaternion_yaw``)
``velocity``        (N, 2)     (vx, vy) m/s in the evaluation frame; NaN = unknown
``attribute``       (N,) str   one of :data:`~labelfactory.eval.constants.ATTRIBUTE_NAMES` or ''
``score``           (N,)       detection score; -1 for GT
``num_pts``         (N,) int   LiDAR + radar points in a GT box; -1 for predictions
``ego_translation`` (N, 3)     box centre minus the ego position, metres (class-range filter)
=================== ========== ============================================================

Row order matters exactly as in the devkit: a sample's boxes keep their row order (the first of
two equidistant GT boxes wins a match) and samples are concatenated in order of first appearance
(score ties between samples go to the later one, see :mod:`labelfactory.eval.matching`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.eval.constants import ATTRIBUTE_NAMES
from labelfactory.geometry.boxes import as_boxes
from labelfactory.geometry.rotations import quaternion_yaw

_ARRAY_FIELDS = (
    "sample",
    "name",
    "translation",
    "size",
    "yaw",
    "velocity",
    "attribute",
    "score",
    "num_pts",
    "ego_translation",
)


def _str_column(values: Any, n: int, fill: str) -> np.ndarray:
    if values is None:
        return np.full(n, fill, dtype=f"<U{max(len(fill), 1)}")
    arr = np.asarray(values)
    if arr.size == 0:
        return np.zeros(0, dtype="<U1")
    return arr.astype(str).reshape(-1)


@dataclass(frozen=True, eq=False)
class EvalBoxes:
    """N boxes as numpy columns (see the module docstring for the fields).

    ``velocity``, ``attribute``, ``score``, ``num_pts`` and ``ego_translation`` are optional at
    construction: they default to NaN, '', -1, -1 and ``translation`` (i.e. the evaluation frame
    is centred on the ego vehicle). ``source`` names the origin (a file, "predictions") in error
    messages. Construction validates shapes, finiteness, positive sizes, class and attribute
    names and raises :class:`~labelfactory.errors.DataError` / ``UnknownClassError``.
    """

    sample: np.ndarray
    name: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray | None = None
    attribute: np.ndarray | None = None
    score: np.ndarray | None = None
    num_pts: np.ndarray | None = None
    ego_translation: np.ndarray | None = None
    source: str = field(default="eval boxes", compare=False)

    def __post_init__(self) -> None:
        translation = np.asarray(self.translation, dtype=np.float64).reshape(-1, 3)
        n = translation.shape[0]
        set_ = object.__setattr__
        set_(self, "translation", translation)
        set_(self, "sample", _str_column(self.sample, n, ""))
        set_(self, "name", _str_column(self.name, n, ""))
        set_(self, "size", np.asarray(self.size, dtype=np.float64).reshape(-1, 3))
        set_(self, "yaw", np.asarray(self.yaw, dtype=np.float64).reshape(-1))
        vel = np.full((n, 2), np.nan) if self.velocity is None else np.asarray(self.velocity, dtype=np.float64)
        set_(self, "velocity", vel.reshape(-1, 2))
        set_(self, "attribute", _str_column(self.attribute, n, ""))
        score = np.full(n, -1.0) if self.score is None else np.asarray(self.score, dtype=np.float64)
        set_(self, "score", score.reshape(-1))
        num_pts = np.full(n, -1, dtype=np.int64) if self.num_pts is None else np.asarray(self.num_pts)
        if num_pts.size and not np.issubdtype(num_pts.dtype, np.integer):
            if not np.all(np.isfinite(num_pts)) or np.any(num_pts != np.round(num_pts)):
                raise DataError("num_pts must be integers", where=self.source, fix="pass point counts as ints")
        set_(self, "num_pts", num_pts.astype(np.int64).reshape(-1))
        ego = translation.copy() if self.ego_translation is None else np.asarray(self.ego_translation, dtype=np.float64)
        set_(self, "ego_translation", ego.reshape(-1, 3))
        self._validate()

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        n = len(self)
        for name in _ARRAY_FIELDS:
            if getattr(self, name).shape[0] != n:
                raise DataError(
                    f"column {name!r} has {getattr(self, name).shape[0]} rows for {n} boxes",
                    where=self.source,
                    fix="give every column one entry per box",
                )
        if n == 0:
            return
        for name in ("translation", "size", "yaw", "score", "ego_translation"):
            bad = ~np.all(np.isfinite(getattr(self, name).reshape(n, -1)), axis=1)
            if bad.any():
                self._raise_rows(f"{name} must be finite", bad, f"remove or repair the boxes with non-finite {name}")
        bad = np.any(np.isinf(self.velocity), axis=1)
        if bad.any():
            self._raise_rows("velocity may be NaN (unknown) but not infinite", bad, "write NaN for unknown velocity")
        bad = ~np.all(self.size > 0, axis=1)
        if bad.any():
            self._raise_rows("size (w, l, h) must be > 0", bad, "drop degenerate boxes or clamp their size")
        known = np.zeros(n, dtype=bool)
        for c in CLASSES:
            known |= self.name == c
        if not known.all():
            first = int(np.flatnonzero(~known)[0])
            raise UnknownClassError(
                f"unknown detection class {self.name[first]!r} (row {first}, sample {self.sample[first]!r})",
                where=self.source,
                fix=f"map names to one of {', '.join(CLASSES)} with the dataset's labelfactory.classes.CategoryMap",
            )
        known = self.attribute == ""
        for a in ATTRIBUTE_NAMES:
            known |= self.attribute == a
        if not known.all():
            self._raise_rows(
                f"unknown attribute {self.attribute[~known][0]!r}", ~known, f"use '' or one of {', '.join(ATTRIBUTE_NAMES)}"
            )

    def _raise_rows(self, message: str, bad: np.ndarray, fix: str) -> None:
        rows = np.flatnonzero(bad)
        first = int(rows[0])
        raise DataError(
            f"{message}: {rows.size} box(es), first row {first} (sample {self.sample[first]!r})",
            where=self.source,
            fix=fix,
        )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def empty(cls, source: str = "eval boxes") -> "EvalBoxes":
        return cls(np.zeros(0, "<U1"), np.zeros(0, "<U1"), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), source=source)

    @classmethod
    def from_boxes(
        cls,
        sample: Sequence[str] | np.ndarray,
        name: Sequence[str] | np.ndarray,
        boxes: np.ndarray,
        score: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
        attribute: Sequence[str] | np.ndarray | None = None,
        num_pts: np.ndarray | None = None,
        ego_translation: np.ndarray | None = None,
        source: str = "eval boxes",
    ) -> "EvalBoxes":
        """From labelfactory boxes ``(N, 7)`` ``(x, y, z, l, w, h, yaw)`` (see ``geometry.boxes``).

        The boxes' frame becomes the evaluation frame. The devkit scores GLOBAL boxes; since
        nuScenes' LIDAR_TOP is tilted against global z, LiDAR-frame boxes do not give its numbers
        (:mod:`labelfactory.eval.run_boxes` takes a run's boxes to the global frame). The
        class-range filter reads ``ego_translation`` (centre minus the ego position, default:
        the centre itself).
        """
        b = as_boxes(boxes, "boxes")
        return cls(
            sample=sample,
            name=name,
            translation=b[:, :3],
            size=b[:, [4, 3, 5]],
            yaw=b[:, 6],
            velocity=velocity,
            attribute=attribute,
            score=score,
            num_pts=num_pts,
            ego_translation=ego_translation,
            source=source,
        )

    @classmethod
    def from_records(cls, records: Iterable[Mapping[str, Any]], source: str = "eval boxes") -> "EvalBoxes":
        """From devkit-serialised box dicts (``DetectionBox.serialize()`` / submission entries).

        Keys: ``sample_token, translation, size, rotation (w, x, y, z), velocity, detection_name``
        and optionally ``detection_score`` (default -1), ``attribute_name`` (''),
        ``num_pts`` (-1), ``ego_translation`` (default: ``translation``). ``None`` velocity
        entries (JSON ``null``) mean NaN.
        """
        records = list(records)
        if not records:
            return cls.empty(source)
        try:
            rotation = np.array([r["rotation"] for r in records], dtype=np.float64).reshape(-1, 4)
            translation = np.array([r["translation"] for r in records], dtype=np.float64)
            velocity = np.array(
                [[np.nan if v is None else v for v in r["velocity"]] for r in records], dtype=np.float64
            )
            ego = np.array([r.get("ego_translation", r["translation"]) for r in records], dtype=np.float64)
            return cls(
                sample=[r["sample_token"] for r in records],
                name=[r["detection_name"] for r in records],
                translation=translation,
                size=np.array([r["size"] for r in records], dtype=np.float64),
                yaw=quaternion_yaw(rotation),
                velocity=velocity,
                attribute=[r.get("attribute_name", "") for r in records],
                score=np.array([r.get("detection_score", -1.0) for r in records], dtype=np.float64),
                num_pts=np.array([r.get("num_pts", -1) for r in records], dtype=np.int64),
                ego_translation=ego,
                source=source,
            )
        except KeyError as exc:
            raise DataError(f"box record misses key {exc}", where=source,
                            fix="write boxes in the nuScenes submission format") from None
        except ValueError as exc:
            raise DataError(f"malformed box record: {exc}", where=source,
                            fix="translation/size need 3 numbers, rotation 4, velocity 2") from None

    @classmethod
    def concatenate(cls, parts: Sequence["EvalBoxes"], source: str | None = None) -> "EvalBoxes":
        """Rows of ``parts`` one after another."""
        if not parts:
            return cls.empty(source or "eval boxes")
        cols = {f: np.concatenate([getattr(p, f) for p in parts]) for f in _ARRAY_FIELDS}
        return cls(**cols, source=source or parts[0].source)

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return int(self.translation.shape[0])

    def __repr__(self) -> str:
        return f"EvalBoxes({len(self)} boxes, source={self.source!r})"

    def select(self, index: np.ndarray | slice) -> "EvalBoxes":
        """Rows ``index`` (bool mask, integer indices or slice), order kept; no re-validation."""
        out = object.__new__(EvalBoxes)
        for f in _ARRAY_FIELDS:
            object.__setattr__(out, f, getattr(self, f)[index])
        object.__setattr__(out, "source", self.source)
        return out

    def samples(self) -> list[str]:
        """Distinct sample ids in order of first appearance (devkit ``sample_tokens``)."""
        if len(self) == 0:
            return []
        _, first = np.unique(self.sample, return_index=True)
        return self.sample[np.sort(first)].tolist()

    def to_boxes(self) -> np.ndarray:
        """The boxes in labelfactory's convention, ``(N, 7)`` ``(x, y, z, l, w, h, yaw)``."""
        return np.concatenate([self.translation, self.size[:, [1, 0, 2]], self.yaw[:, None]], axis=1)

    def to_records(self) -> list[dict]:
        """Devkit-style dicts (rotation as a yaw quaternion), the inverse of :meth:`from_records`."""
        from labelfactory.geometry.rotations import yaw_to_quaternion

        rot = yaw_to_quaternion(self.yaw)
        return [
            {
                "sample_token": str(self.sample[i]),
                "translation": self.translation[i].tolist(),
                "size": self.size[i].tolist(),
                "rotation": rot[i].tolist(),
                "velocity": [None if np.isnan(v) else float(v) for v in self.velocity[i]],
                "ego_translation": self.ego_translation[i].tolist(),
                "num_pts": int(self.num_pts[i]),
                "detection_name": str(self.name[i]),
                "detection_score": float(self.score[i]),
                "attribute_name": str(self.attribute[i]),
            }
            for i in range(len(self))
        ]

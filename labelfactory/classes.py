"""Class vocabulary, the category-map record, seen/unseen splits and common-knowledge size priors.

The vocabulary is the 10 nuScenes detection classes, in the devkit's evaluation order. Every
dataset adapter maps its own category names into it through its own :class:`CategoryMap`
(defined next to the adapter, e.g. ``labelfactory.data.kitti.KITTI_CATEGORIES``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from labelfactory.errors import UnknownClassError

#: The 10 nuScenes detection classes, in nuscenes-devkit ``class_range`` order.
CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}

#: Common-knowledge object sizes (l, w, h) in metres: typical manufacturer / road-code figures,
#: *not* statistics of any annotated dataset, so unseen classes get no label leak. Sources:
#: a mid-size sedan (~4.5 x 1.8 x 1.5 m), a rigid delivery truck (~7 x 2.5 x 3 m), a 12 m city
#: bus (2.55 m wide, 3.2 m high, EU limits), a semi-trailer (~12 x 2.55 x 3.8 m), a compact
#: excavator/loader (~6 x 2.8 x 3 m), an adult (~0.6 x 0.6 x 1.75 m), a motorcycle (~2.1 x 0.8 x
#: 1.4 m with rider), a bicycle (~1.75 x 0.6 x 1.3 m with rider), a 70 cm road cone (0.4 x 0.4 x
#: 0.75 m incl. base) and a jersey/plastic road barrier element (~2 m long, 0.6 m deep, 1 m high).
COMMON_SIZE_PRIORS: dict[str, tuple[float, float, float]] = {
    "car": (4.5, 1.85, 1.55),
    "truck": (7.0, 2.5, 3.0),
    "bus": (11.5, 2.55, 3.2),
    "trailer": (12.0, 2.55, 3.8),
    "construction_vehicle": (6.0, 2.8, 3.0),
    "pedestrian": (0.6, 0.6, 1.75),
    "motorcycle": (2.1, 0.8, 1.4),
    "bicycle": (1.75, 0.6, 1.3),
    "traffic_cone": (0.4, 0.4, 0.75),
    "barrier": (0.6, 2.0, 1.0),
}

#: nuScenes train-set mean sizes (OpenPCDet anchors), used only by the FnP-faithful GBS preset
#: for comparison with the paper. They leak unseen-class statistics; the default preset uses
#: :data:`COMMON_SIZE_PRIORS`.
NUSCENES_MEAN_SIZES: dict[str, tuple[float, float, float]] = {
    "car": (4.63, 1.97, 1.74),
    "truck": (6.93, 2.51, 2.84),
    "construction_vehicle": (6.37, 2.85, 3.19),
    "bus": (10.5, 2.94, 3.47),
    "trailer": (12.29, 2.90, 3.87),
    "barrier": (0.50, 2.53, 0.98),
    "motorcycle": (2.11, 0.77, 1.47),
    "bicycle": (1.70, 0.60, 1.28),
    "pedestrian": (0.73, 0.67, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
}


def check_class(name: str, where: str | None = None) -> str:
    """Return ``name`` if it is a detection class, else raise :class:`UnknownClassError`."""
    if name not in CLASS_INDEX:
        raise UnknownClassError(
            f"unknown class {name!r}",
            where=where,
            fix=f"use one of {', '.join(CLASSES)} (or map the dataset name in its adapter's CategoryMap)",
        )
    return name


#: Classes whose heading is defined only up to a half turn (nuScenes AOE uses period pi).
HALF_TURN_SYMMETRIC: frozenset[str] = frozenset({"barrier"})
#: Classes without a heading at all (nuScenes ignores their orientation error).
HEADINGLESS: frozenset[str] = frozenset({"traffic_cone"})


@dataclass(frozen=True)
class Split:
    """A seen/unseen partition of :data:`CLASSES`."""

    name: str
    seen: tuple[str, ...]
    unseen: tuple[str, ...]

    def __post_init__(self) -> None:
        for c in (*self.seen, *self.unseen):
            check_class(c, where=f"split {self.name!r}")
        overlap = set(self.seen) & set(self.unseen)
        if overlap:
            raise UnknownClassError(
                f"classes {sorted(overlap)} are both seen and unseen",
                where=f"split {self.name!r}",
                fix="list each class in exactly one of seen/unseen",
            )

    def is_seen(self, name: str) -> bool:
        return name in self.seen

    def group(self, name: str) -> str | None:
        """``"seen"``, ``"unseen"`` or None (a class outside the split) of one class name."""
        return "seen" if name in self.seen else "unseen" if name in self.unseen else None

    def seen_mask(self, names: list[str] | tuple[str, ...] | np.ndarray) -> np.ndarray:
        """(N,) bool: True where ``names[i]`` is a seen class."""
        return np.array([n in self.seen for n in names], dtype=bool)

    def unseen_mask(self, names: list[str] | tuple[str, ...] | np.ndarray) -> np.ndarray:
        """(N,) bool: True where ``names[i]`` is an unseen class (False outside the split)."""
        return np.array([n in self.unseen for n in names], dtype=bool)


_NOVEL4_UNSEEN = ("truck", "bus", "motorcycle", "traffic_cone")
_NOVEL7_SEEN = ("car", "bicycle", "pedestrian")

SPLITS: dict[str, Split] = {
    "novel4": Split("novel4", tuple(c for c in CLASSES if c not in _NOVEL4_UNSEEN), _NOVEL4_UNSEEN),
    "novel7": Split("novel7", _NOVEL7_SEEN, tuple(c for c in CLASSES if c not in _NOVEL7_SEEN)),
}


def get_split(name: str, seen: list[str] | None = None, unseen: list[str] | None = None) -> Split:
    """A named split, or a user-defined one when ``seen``/``unseen`` are given."""
    if seen is not None or unseen is not None:
        seen_t = tuple(seen or [c for c in CLASSES if c not in (unseen or [])])
        unseen_t = tuple(unseen or [c for c in CLASSES if c not in seen_t])
        return Split(name, seen_t, unseen_t)
    if name not in SPLITS:
        raise UnknownClassError(
            f"unknown split {name!r}",
            where="classes.split",
            fix=f"use one of {sorted(SPLITS)} or give classes.seen / classes.unseen lists",
        )
    return SPLITS[name]


@dataclass(frozen=True)
class CategoryMap:
    """How one dataset's category names become detection classes.

    ``names``: category -> detection class, or None for 'not a GT object' (e.g. KITTI
    ``DontCare``). ``passthrough``: a detection-class name maps to itself. ``ignored_prefixes``:
    categories starting with one of these are not GT objects. Lookups try ``names``, then the
    passthrough, then the prefixes.
    """

    dataset: str
    names: Mapping[str, str | None] = field(default_factory=dict)
    passthrough: bool = True
    ignored_prefixes: tuple[str, ...] = ()

    def to_class(self, name: str) -> str | None:
        """The detection class of category ``name``; None means 'not a GT object'.

        Raises :class:`UnknownClassError` for names the map has never seen, so a typo or a new
        category never silently drops boxes.
        """
        if name in self.names:
            return self.names[name]
        if self.passthrough and name in CLASS_INDEX:
            return name
        if self.ignored_prefixes and name.startswith(self.ignored_prefixes):
            return None
        raise UnknownClassError(
            f"category {name!r} has no detection-class mapping for dataset {self.dataset!r}",
            fix=f"add it to the {self.dataset} category map (or use a detection-class name: {', '.join(CLASSES)})",
        )

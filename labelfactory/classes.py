"""Class vocabularies, seen/unseen splits, the category-map record and common-knowledge size priors.

A :class:`Vocabulary` is data: its class names in order (the order of every class-index column and
of every model's class channels), one size prior (l, w, h) metres per class, the heading rule of
each class and its named splits. Registered vocabularies (:data:`VOCABULARIES`):

* ``nuscenes`` (the default): the 10 nuScenes detection classes in the devkit's evaluation order,
  named splits ``novel4`` and ``novel7``; the nuScenes evaluation and the synthetic generator use
  only this one;
* ``kitti``: Car, Pedestrian, Cyclist, Van, Truck, every class with a heading, no named split.

A run picks one with ``[classes] vocabulary = "<name>"`` or a table of its own
(:meth:`Vocabulary.from_table`); a :class:`Split` carries its vocabulary, so code holding the split
asks it for names, indices and priors. Every dataset adapter maps its own category names into
the vocabulary through a :class:`CategoryMap` (defined next to the adapter, e.g.
``labelfactory.data.kitti.KITTI_CATEGORIES``). The module constants :data:`CLASSES`,
:data:`CLASS_INDEX`, :data:`COMMON_SIZE_PRIORS`, :data:`HALF_TURN_SYMMETRIC` and
:data:`HEADINGLESS` are the nuScenes vocabulary's, for nuScenes-only code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

import numpy as np

from labelfactory.errors import UnknownClassError

Size = tuple[float, float, float]
#: How a class's heading is defined: ``full`` (yaw in [-pi, pi)), ``half_turn`` (only up to a
#: half turn: nuScenes AOE uses period pi) or ``none`` (no heading; orientation error ignored).
Heading = Literal["full", "half_turn", "none"]
DEFAULT_VOCABULARY = "nuscenes"


@dataclass(frozen=True, repr=False)
class Vocabulary:
    """One class vocabulary.

    ``classes``: names in order (index i = class channel i). ``priors``: (l, w, h) metres per class,
    in ``classes`` order. ``half_turn`` / ``headingless``: classes whose heading is defined only up
    to a half turn / not at all (every other class has a full heading). ``splits``: named splits,
    (name, seen, unseen) triples. ``index``: class -> position (derived).
    """

    name: str
    classes: tuple[str, ...]
    priors: tuple[Size, ...]
    half_turn: frozenset[str] = frozenset()
    headingless: frozenset[str] = frozenset()
    splits: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = ()
    index: Mapping[str, int] = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        where = f"vocabulary {self.name!r}"
        if not self.classes:
            raise UnknownClassError("a vocabulary needs at least one class", where=where, fix="list its class names")
        if len(set(self.classes)) != len(self.classes):
            dupes = sorted({c for c in self.classes if self.classes.count(c) > 1})
            raise UnknownClassError(f"classes {dupes} are listed twice", where=where, fix="list each class once")
        if len(self.priors) != len(self.classes):
            raise UnknownClassError(f"{len(self.classes)} classes but {len(self.priors)} size priors", where=where,
                                    fix="give one (l, w, h) prior per class")
        for name, prior in zip(self.classes, self.priors):
            if len(prior) != 3 or not all(float(v) > 0 for v in prior):
                raise UnknownClassError(f"size prior of {name!r} must be three positive metres (l, w, h), got {prior}",
                                        where=where, fix="give [l, w, h] > 0")
        object.__setattr__(self, "index", {c: i for i, c in enumerate(self.classes)})
        for c in (*self.half_turn, *self.headingless):
            self.check(c, where=f"{where} heading rules")
        for split_name, seen, unseen in self.splits:
            Split(split_name, seen, unseen, self)

    def __repr__(self) -> str:
        return f"Vocabulary({self.name!r}: {', '.join(self.classes)})"

    @property
    def size_priors(self) -> dict[str, Size]:
        """class -> (l, w, h) metres."""
        return dict(zip(self.classes, self.priors))

    def check(self, name: str, where: str | None = None) -> str:
        """Return ``name`` if it is a class of this vocabulary, else raise :class:`UnknownClassError`."""
        if name not in self.index:
            raise UnknownClassError(
                f"unknown class {name!r} (vocabulary {self.name!r})",
                where=where,
                fix=f"use one of {', '.join(self.classes)} (or map the dataset name in its adapter's CategoryMap)",
            )
        return name

    def heading(self, name: str) -> Heading:
        """The heading rule of class ``name``."""
        self.check(name)
        return "none" if name in self.headingless else "half_turn" if name in self.half_turn else "full"

    def has_heading(self, name: str) -> bool:
        """True where the yaw of class ``name`` is defined (at least up to a half turn)."""
        return self.heading(name) != "none"

    def has_direction(self, name: str) -> bool:
        """True where the half turn of class ``name``'s yaw is defined too (front differs from back)."""
        return self.heading(name) == "full"

    def split(self, name: str, seen: list[str] | None = None, unseen: list[str] | None = None) -> Split:
        """A named split of this vocabulary, or a user-defined one when ``seen``/``unseen`` are given
        (the missing list is the rest of the vocabulary)."""
        if seen is not None or unseen is not None:
            seen_t = tuple(seen or [c for c in self.classes if c not in (unseen or [])])
            unseen_t = tuple(unseen or [c for c in self.classes if c not in seen_t])
            return Split(name, seen_t, unseen_t, self)
        named = {n: (s, u) for n, s, u in self.splits}
        if name not in named:
            owners = [v.name for v in VOCABULARIES.values() if name in {n for n, _, _ in v.splits}]
            hint = f" (it belongs to vocabulary {owners[0]!r})" if owners else ""
            raise UnknownClassError(
                f"vocabulary {self.name!r} has no split {name!r}{hint}",
                where="classes.split",
                fix=(f"use one of {sorted(named)} or " if named else "") + "give classes.seen / classes.unseen lists "
                    f"of {', '.join(self.classes)}",
            )
        return Split(name, *named[name], self)

    def to_table(self) -> dict[str, Any]:
        """The vocabulary as a ``[classes.vocabulary]`` table (inverse of :meth:`from_table`)."""
        priors = {c: list(p) for c, p in zip(self.classes, self.priors)}
        return {"name": self.name, "classes": list(self.classes), "size_priors": priors,
                "half_turn": sorted(self.half_turn), "headingless": sorted(self.headingless)}

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> Vocabulary:
        """A user vocabulary: ``name``, ``classes`` (names in order), ``size_priors`` (class -> [l, w, h]
        metres, every class), optional ``half_turn`` / ``headingless`` class lists."""
        name = str(table.get("name", "custom"))
        classes = tuple(str(c) for c in table.get("classes", ()))
        priors = dict(table.get("size_priors", {}))
        where = f"classes.vocabulary ({name})"
        missing = [c for c in classes if c not in priors]
        extra = sorted(set(priors) - set(classes))
        if missing or extra:
            raise UnknownClassError(
                f"size_priors must name exactly the vocabulary's classes (missing {missing}, not classes {extra})",
                where=where, fix="give classes.vocabulary.size_priors = { <class> = [l, w, h], ... } for every class")
        vocabulary = cls(name, classes, tuple(tuple(float(v) for v in priors[c]) for c in classes),
                         frozenset(table.get("half_turn", ())), frozenset(table.get("headingless", ())))
        registered = VOCABULARIES.get(name)
        if registered is not None and (vocabulary.to_table() != registered.to_table()):
            raise UnknownClassError(f"a vocabulary table of its own may not take the registered name {name!r}",
                                    where=where, fix=f'rename it, or write classes.vocabulary = "{name}"')
        return registered or vocabulary


def get_vocabulary(spec: str | Mapping[str, Any] | Vocabulary = DEFAULT_VOCABULARY) -> Vocabulary:
    """A registered vocabulary by name, a user table (:meth:`Vocabulary.from_table`) or ``spec`` itself."""
    if isinstance(spec, Vocabulary):
        return spec
    if isinstance(spec, Mapping):
        return Vocabulary.from_table(spec)
    if spec not in VOCABULARIES:
        raise UnknownClassError(f"unknown vocabulary {spec!r}", where="classes.vocabulary",
                                fix=f"use one of {sorted(VOCABULARIES)} or a table with classes and size_priors")
    return VOCABULARIES[spec]


@dataclass(frozen=True)
class Split:
    """A seen/unseen partition of (part of) ``vocabulary``'s classes (the nuScenes one by default)."""

    name: str
    seen: tuple[str, ...]
    unseen: tuple[str, ...]
    vocabulary: Vocabulary = None  # type: ignore[assignment]  # None -> the nuScenes vocabulary

    def __post_init__(self) -> None:
        if self.vocabulary is None:
            object.__setattr__(self, "vocabulary", NUSCENES)
        for c in (*self.seen, *self.unseen):
            self.vocabulary.check(c, where=f"split {self.name!r}")
        overlap = set(self.seen) & set(self.unseen)
        if overlap:
            raise UnknownClassError(
                f"classes {sorted(overlap)} are both seen and unseen",
                where=f"split {self.name!r}",
                fix="list each class in exactly one of seen/unseen",
            )

    @property
    def classes(self) -> tuple[str, ...]:
        """Every class of the vocabulary, in order (class index i = ``classes[i]``)."""
        return self.vocabulary.classes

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

#: Two sets of sizes (l, w, h) in metres per nuScenes class: common-knowledge figures
#: (:data:`COMMON_SIZE_PRIORS`, the nuScenes vocabulary's priors): typical manufacturer / road-code
#: figures, *not* statistics of any annotated dataset, so unseen classes get no label leak. Sources:
#: a mid-size sedan (~4.5 x 1.8 x 1.5 m), a rigid delivery truck (~7 x 2.5 x 3 m), a 12 m city
#: bus (2.55 m wide, 3.2 m high, EU limits), a semi-trailer (~12 x 2.55 x 3.8 m), a compact
#: excavator/loader (~6 x 2.8 x 3 m), an adult (~0.6 x 0.6 x 1.75 m), a motorcycle (~2.1 x 0.8 x
#: 1.4 m with rider), a bicycle (~1.75 x 0.6 x 1.3 m with rider), a 70 cm road cone (0.4 x 0.4 x
#: 0.75 m incl. base) and a jersey/plastic road barrier element (~2 m long, 0.6 m deep, 1 m high).
#: And nuScenes train-set mean sizes (OpenPCDet anchors, :data:`NUSCENES_MEAN_SIZES`), used only by
#: the FnP-faithful GBS preset for comparison with the paper: they leak unseen-class statistics.
_NUSCENES_SIZES: dict[str, tuple[Size, Size]] = {
    # class: (common knowledge, nuScenes train mean)
    "car": ((4.5, 1.85, 1.55), (4.63, 1.97, 1.74)),
    "truck": ((7.0, 2.5, 3.0), (6.93, 2.51, 2.84)),
    "bus": ((11.5, 2.55, 3.2), (10.5, 2.94, 3.47)),
    "trailer": ((12.0, 2.55, 3.8), (12.29, 2.90, 3.87)),
    "construction_vehicle": ((6.0, 2.8, 3.0), (6.37, 2.85, 3.19)),
    "pedestrian": ((0.6, 0.6, 1.75), (0.73, 0.67, 1.77)),
    "motorcycle": ((2.1, 0.8, 1.4), (2.11, 0.77, 1.47)),
    "bicycle": ((1.75, 0.6, 1.3), (1.70, 0.60, 1.28)),
    "traffic_cone": ((0.4, 0.4, 0.75), (0.41, 0.41, 1.07)),
    "barrier": ((0.6, 2.0, 1.0), (0.50, 2.53, 0.98)),
}
COMMON_SIZE_PRIORS: dict[str, Size] = {c: sizes[0] for c, sizes in _NUSCENES_SIZES.items()}
NUSCENES_MEAN_SIZES: dict[str, Size] = {c: sizes[1] for c, sizes in _NUSCENES_SIZES.items()}

#: Classes whose heading is defined only up to a half turn (nuScenes AOE uses period pi).
HALF_TURN_SYMMETRIC: frozenset[str] = frozenset({"barrier"})
#: Classes without a heading at all (nuScenes ignores their orientation error).
HEADINGLESS: frozenset[str] = frozenset({"traffic_cone"})

_NOVEL4_UNSEEN = ("truck", "bus", "motorcycle", "traffic_cone")
_NOVEL7_SEEN = ("car", "bicycle", "pedestrian")

#: The default vocabulary: nuScenes' 10 detection classes, its named splits novel4 / novel7.
NUSCENES = Vocabulary(
    "nuscenes",
    CLASSES,
    tuple(COMMON_SIZE_PRIORS[c] for c in CLASSES),
    half_turn=HALF_TURN_SYMMETRIC,
    headingless=HEADINGLESS,
    splits=(
        ("novel4", tuple(c for c in CLASSES if c not in _NOVEL4_UNSEEN), _NOVEL4_UNSEEN),
        ("novel7", _NOVEL7_SEEN, tuple(c for c in CLASSES if c not in _NOVEL7_SEEN)),
    ),
)

#: KITTI's object classes (label_2 type names). Size priors are common-knowledge figures of the
#: German fleet KITTI drove among, not KITTI statistics: a compact car (~4.0 x 1.75 x 1.5 m), an
#: adult (~0.6 x 0.6 x 1.75 m), a bicycle with its rider (~1.75 x 0.6 x 1.7 m), a panel van
#: (~5.0 x 1.9 x 2.0 m, e.g. a 3.5 t delivery van) and a rigid truck (~7 x 2.5 x 3 m). Every class
#: has a heading; no named split (give classes.seen / classes.unseen).
KITTI = Vocabulary(
    "kitti",
    ("Car", "Pedestrian", "Cyclist", "Van", "Truck"),
    ((4.0, 1.75, 1.5), (0.6, 0.6, 1.75), (1.75, 0.6, 1.7), (5.0, 1.9, 2.0), (7.0, 2.5, 3.0)),
)

#: name -> registered vocabulary.
VOCABULARIES: dict[str, Vocabulary] = {v.name: v for v in (NUSCENES, KITTI)}
#: The nuScenes vocabulary's named splits.
SPLITS: dict[str, Split] = {n: NUSCENES.split(n) for n, _, _ in NUSCENES.splits}


def check_class(name: str, where: str | None = None, vocabulary: Vocabulary = NUSCENES) -> str:
    """Return ``name`` if it is a class of ``vocabulary``, else raise :class:`UnknownClassError`."""
    return vocabulary.check(name, where)


def get_split(name: str, seen: list[str] | None = None, unseen: list[str] | None = None,
              vocabulary: Vocabulary = NUSCENES) -> Split:
    """A named split of ``vocabulary``, or a user-defined one when ``seen``/``unseen`` are given."""
    return vocabulary.split(name, seen, unseen)


@dataclass(frozen=True)
class CategoryMap:
    """How one dataset's category names become classes of ``vocabulary``.

    ``names``: category -> class, or None for 'not a GT object' (e.g. KITTI ``DontCare``).
    ``passthrough``: a class name maps to itself. ``ignored_prefixes``: categories starting with
    one of these are not GT objects. Lookups try ``names``, then the passthrough, then the prefixes.
    """

    dataset: str
    names: Mapping[str, str | None] = field(default_factory=dict)
    passthrough: bool = True
    ignored_prefixes: tuple[str, ...] = ()
    vocabulary: Vocabulary = None  # type: ignore[assignment]  # None -> the nuScenes vocabulary

    def __post_init__(self) -> None:
        if self.vocabulary is None:
            object.__setattr__(self, "vocabulary", NUSCENES)

    def to_class(self, name: str) -> str | None:
        """The class of category ``name``; None means 'not a GT object'.

        Raises :class:`UnknownClassError` for names the map has never seen, so a typo or a new
        category never silently drops boxes.
        """
        if name in self.names:
            return self.names[name]
        if self.passthrough and name in self.vocabulary.index:
            return name
        if self.ignored_prefixes and name.startswith(self.ignored_prefixes):
            return None
        raise UnknownClassError(
            f"category {name!r} has no detection-class mapping for dataset {self.dataset!r}",
            fix=f"add it to the {self.dataset} category map (or use a class name of vocabulary "
                f"{self.vocabulary.name!r}: {', '.join(self.vocabulary.classes)})",
        )

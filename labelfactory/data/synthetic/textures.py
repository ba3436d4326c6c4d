"""Procedural face textures of object parts (BGR uint8), one family per part *look*.

:func:`part_textures` paints the five visible faces of a part: ``front`` (+x), ``back`` (-x),
``side`` (the +y face seen from outside, front of the object on the left; the -y face is its
mirror image), ``top`` and ``bottom``. Texture size follows the part size at
:data:`PX_PER_M` texels per metre. Colours are drawn per object from class palettes (car paints,
clothing, safety yellow, ...) with jitter, so objects of one class differ in appearance.
"""

from __future__ import annotations

import cv2
import numpy as np

PX_PER_M = 14.0
_GLASS = (62, 52, 45)
_TYRE = (28, 28, 30)
_CAR_PAINTS = np.array([(235, 235, 235), (30, 30, 32), (185, 185, 190), (110, 110, 115), (110, 50, 25), (40, 40, 175),
                        (170, 110, 40), (150, 175, 200), (50, 80, 40), (30, 120, 210)], dtype=np.float64)
_CAR_WEIGHTS = np.array([0.24, 0.18, 0.16, 0.12, 0.07, 0.07, 0.05, 0.05, 0.03, 0.03])
_CLOTHES = np.array([(40, 40, 40), (120, 60, 30), (200, 200, 200), (40, 40, 160), (60, 110, 60), (30, 140, 200),
                     (150, 120, 100), (90, 40, 90), (20, 20, 90), (80, 80, 80)], dtype=np.float64)
_SKIN = np.array([(150, 180, 225), (110, 140, 190), (70, 95, 140), (45, 65, 100)], dtype=np.float64)


def _colour(rng: np.random.Generator, palette: np.ndarray, weights: np.ndarray | None = None, jitter: float = 12.0):
    base = palette[rng.choice(len(palette), p=weights)]
    return tuple(float(c) for c in np.clip(base + rng.normal(0, jitter, 3), 0, 255))


def _canvas(w_m: float, h_m: float, colour) -> np.ndarray:
    w, h = (int(np.clip(round(x * PX_PER_M), 6, 160)) for x in (w_m, h_m))
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = np.asarray(colour, dtype=np.uint8)
    return img


def _rect(img: np.ndarray, u0: float, v0: float, u1: float, v1: float, colour) -> None:
    """Fill the rectangle given in fractions of the texture width/height."""
    h, w = img.shape[:2]
    cv2.rectangle(img, (int(u0 * w), int(v0 * h)), (max(int(u0 * w), int(u1 * w) - 1), max(int(v0 * h), int(v1 * h) - 1)),
                  colour, -1)


def _wheels(img: np.ndarray, length: float, height: float, at: tuple[float, ...], radius_m: float = 0.33) -> None:
    h, w = img.shape[:2]
    r = max(2, int(radius_m * PX_PER_M))
    for u in at:
        centre = (int(u * w), int(h - min(r, h // 2)))
        cv2.circle(img, centre, r, _TYRE, -1)
        cv2.circle(img, centre, max(1, r // 2), (140, 140, 145), -1)


def _grain(img: np.ndarray, rng: np.random.Generator, amount: float = 6.0) -> np.ndarray:
    noise = rng.normal(0, amount, img.shape[:2])[..., None]
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def part_textures(look: str, size: np.ndarray, rng: np.random.Generator, paint: tuple) -> dict[str, np.ndarray]:
    """Textures of one part: ``{"front", "back", "side", "top", "bottom"} -> (H, W, 3) uint8``.

    ``size`` is the part's ``(l, w, h)`` in metres; ``paint`` the object's main colour (BGR),
    shared by its parts so that body and cabin match.
    """
    l, w, h = (float(v) for v in size)
    dark = tuple(0.45 * c for c in paint)
    tex = {"side": _canvas(l, h, paint), "front": _canvas(w, h, paint), "back": _canvas(w, h, paint),
           "top": _canvas(l, w, tuple(min(255.0, 1.08 * c) for c in paint)), "bottom": _canvas(l, w, (25, 25, 25))}
    side, front, back = tex["side"], tex["front"], tex["back"]
    if look in ("car_body", "truck_cab", "chassis", "machine_body"):
        _rect(side, 0.0, 0.82, 1.0, 1.0, dark)
        wheels = {"car_body": (0.18, 0.8), "truck_cab": (0.5,), "chassis": (0.2, 0.75), "machine_body": ()}[look]
        _wheels(side, l, h, wheels, 0.36 if look == "car_body" else 0.5)
        if look == "machine_body":
            _rect(side, 0.0, 0.6, 1.0, 1.0, _TYRE)  # tracks
        if look == "truck_cab":
            _rect(side, 0.1, 0.08, 0.75, 0.42, _GLASS)
            _rect(front, 0.08, 0.08, 0.92, 0.42, _GLASS)
        _rect(front, 0.3, 0.55, 0.7, 0.8, (35, 35, 38))  # grille
        _rect(front, 0.05, 0.35, 0.25, 0.5, (215, 235, 245))  # headlights
        _rect(front, 0.75, 0.35, 0.95, 0.5, (215, 235, 245))
        _rect(back, 0.05, 0.3, 0.22, 0.5, (30, 30, 190))  # tail lights
        _rect(back, 0.78, 0.3, 0.95, 0.5, (30, 30, 190))
        _rect(back, 0.38, 0.55, 0.62, 0.72, (220, 220, 220))  # plate
    elif look in ("car_cabin", "machine_cab"):
        frame = 0.12 if look == "car_cabin" else 0.08
        for face in ("side", "front", "back"):
            _rect(tex[face], frame, frame, 1 - frame, 1.0, _GLASS)
        _rect(side, 0.48, 0.0, 0.54, 1.0, paint)  # B-pillar
    elif look == "cargo":
        for k in range(1, int(l / 0.6)):
            u = k * 0.6 / l
            _rect(side, u, 0.0, u + 0.01, 1.0, tuple(0.85 * c for c in paint))
        stripe = _colour(rng, _CLOTHES, jitter=20)
        _rect(side, 0.0, 0.55, 1.0, 0.68, stripe)
        _rect(back, 0.495, 0.0, 0.505, 1.0, (60, 60, 60))
        _rect(back, 0.4, 0.45, 0.46, 0.55, (50, 50, 50))
    elif look == "bus":
        _rect(side, 0.0, 0.15, 1.0, 0.52, _GLASS)
        for k in range(1, int(l / 1.3)):
            u = k * 1.3 / l
            _rect(side, u, 0.15, u + 0.012, 0.52, paint)
        _rect(side, 0.0, 0.6, 1.0, 0.66, _colour(rng, _CLOTHES, jitter=20))
        _wheels(side, l, h, (0.15, 0.78), 0.5)
        _rect(front, 0.05, 0.08, 0.95, 0.6, _GLASS)
        _rect(front, 0.05, 0.78, 0.2, 0.88, (215, 235, 245))
        _rect(front, 0.8, 0.78, 0.95, 0.88, (215, 235, 245))
        _rect(back, 0.15, 0.15, 0.85, 0.4, _GLASS)
        _rect(back, 0.05, 0.7, 0.18, 0.85, (30, 30, 190))
        _rect(back, 0.82, 0.7, 0.95, 0.85, (30, 30, 190))
    elif look == "bucket":
        _rect(front, 0.0, 0.85, 1.0, 1.0, (90, 90, 95))
    elif look in ("person", "rider"):
        pants = _colour(rng, _CLOTHES, jitter=10)
        split = 0.45 if look == "person" else 0.6
        for face in ("side", "front", "back"):
            _rect(tex[face], 0.0, split, 1.0, 1.0, pants)
        _rect(side, 0.3, 0.0, 0.7, split, tuple(0.8 * c for c in paint))  # arm
    elif look == "head":
        hair = _colour(rng, np.array([(20, 20, 25), (30, 50, 80), (60, 90, 130), (180, 180, 180)]), jitter=8)
        tex["top"][:] = np.asarray(hair, dtype=np.uint8)
        tex["back"][:] = np.asarray(hair, dtype=np.uint8)
        _rect(front, 0.0, 0.0, 1.0, 0.3, hair)
        _rect(side, 0.0, 0.0, 1.0, 0.35, hair)
        _rect(side, 0.5, 0.0, 1.0, 1.0, hair)
    elif look in ("motorcycle_frame", "bicycle_frame"):
        _wheels(side, l, h, (0.2, 0.8), 0.32 if look == "bicycle_frame" else 0.3)
    elif look == "cone":
        for face in ("side", "front", "back"):
            _rect(tex[face], 0.0, 0.35, 1.0, 0.6, (235, 235, 235))
    elif look == "barrier":
        if paint[2] > 150 and paint[0] < 100:  # red plastic barrier: white diagonal stripes
            for face in ("front", "back"):
                img = tex[face]
                hh, ww = img.shape[:2]
                for k in range(-hh, ww, max(4, ww // 5)):
                    cv2.line(img, (k, hh), (k + hh, 0), (235, 235, 235), max(2, ww // 12))
    return {k: _grain(v, rng) for k, v in tex.items()}


def object_paint(name: str, rng: np.random.Generator) -> tuple:
    """Main colour (BGR) of an object of class ``name``."""
    if name == "car":
        return _colour(rng, _CAR_PAINTS, _CAR_WEIGHTS)
    if name in ("truck", "trailer"):
        return _colour(rng, np.array([(235, 235, 235), (200, 200, 200), (40, 40, 170), (140, 80, 30), (60, 130, 60)]),
                       np.array([0.45, 0.2, 0.12, 0.13, 0.1]))
    if name == "bus":
        return _colour(rng, np.array([(235, 235, 235), (40, 40, 190), (150, 90, 30), (50, 140, 60)]))
    if name == "construction_vehicle":
        return _colour(rng, np.array([(20, 190, 240), (10, 130, 240), (20, 170, 200)]), jitter=8)
    if name in ("pedestrian", "bicycle", "motorcycle"):
        return _colour(rng, _CLOTHES)
    if name == "traffic_cone":
        return _colour(rng, np.array([(20, 100, 245)]), jitter=8)
    if name == "barrier":
        return _colour(rng, np.array([(40, 40, 200), (170, 172, 170), (20, 160, 240)]), np.array([0.5, 0.35, 0.15]))
    raise ValueError(f"no paint for class {name!r}")


def look_paint(look: str, paint: tuple, rng: np.random.Generator) -> tuple:
    """Colour of a part with ``look`` on an object whose main colour is ``paint`` (BGR)."""
    if look == "head":
        return _colour(rng, _SKIN, jitter=8)
    if look in ("bicycle_frame", "motorcycle_frame"):
        return _colour(rng, np.array([(30, 30, 30), (150, 150, 155), (40, 40, 170), (160, 90, 30)]))
    if look in ("chassis", "cone_base"):
        return (38.0, 38.0, 40.0)
    if look == "rider":
        return _colour(rng, _CLOTHES)
    return paint

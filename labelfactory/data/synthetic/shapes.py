"""Object geometry: each object is a few axis-aligned boxes ("parts") in its own frame.

The object frame has x along the heading, y to the left, z up, with the origin at the GT box
centre. A part is a row ``(cx, cy, cz, l, w, h)`` in metres plus a *look* name (which texture
family paints it, see :mod:`labelfactory.data.synthetic.textures`). Every part stays inside the
GT box shrunk by :data:`INSET` on the sides and top, so LiDAR returns on the surfaces (with range
noise below the inset) always fall inside the GT box; the lowest parts start :data:`FLOOR` above
the box bottom. The GT box is the enclosing box of the object.
"""

from __future__ import annotations

import numpy as np

#: Horizontal and top margin between the visible surfaces and the GT box, metres.
INSET = 0.04
#: Gap between the box bottom and the lowest part, metres.
FLOOR = 0.01


def _part(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> list[float]:
    return [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, x1 - x0, y1 - y0, z1 - z0]


def object_parts(name: str, size: np.ndarray, with_rider: bool) -> tuple[np.ndarray, tuple[str, ...]]:
    """Parts of one object of class ``name`` with GT size ``(l, w, h)``.

    Returns ``parts`` (P, 6) ``(cx, cy, cz, l, w, h)`` in the object frame and their looks (P,).
    ``with_rider`` adds a rider to bicycles and motorcycles.
    """
    l, w, h = (float(v) for v in size)
    X, Y = l / 2 - INSET, w / 2 - INSET  # usable half extents
    b, top = -h / 2 + FLOOR, h / 2 - INSET  # usable z range
    z = lambda frac: -h / 2 + frac * h  # noqa: E731 - height fraction above the box bottom
    if name == "car":
        parts = [_part(-X, X, -Y, Y, b, z(0.52)), _part(-0.3 * l, 0.22 * l, -Y + 0.1, Y - 0.1, z(0.52), top)]
        looks = ("car_body", "car_cabin")
    elif name == "truck":
        cab = min(2.3, 0.3 * l)
        parts = [
            _part(X - cab, X, -Y, Y, b, z(0.82)),
            _part(-X, X - cab - 0.15, -Y, Y, z(0.3), top),
            _part(-X + 0.3, X - cab, -Y + 0.25, Y - 0.25, b, z(0.3)),
        ]
        looks = ("truck_cab", "cargo", "chassis")
    elif name == "bus":
        parts, looks = [_part(-X, X, -Y, Y, b, top)], ("bus",)
    elif name == "trailer":
        parts = [
            _part(-X, X, -Y, Y, z(0.28), top),
            _part(-X + 0.2, -X + 0.3 * l, -Y + 0.15, Y - 0.15, b, z(0.28)),
            _part(X - 1.6, X - 1.3, -Y + 0.4, Y - 0.4, b, z(0.28)),
        ]
        looks = ("cargo", "chassis", "chassis")
    elif name == "construction_vehicle":
        parts = [
            _part(-X, 0.3 * l, -Y, Y, b, z(0.45)),
            _part(-0.35 * l, 0.1 * l, -Y, 0.2 * w, z(0.45), top),
            _part(0.3 * l, X, -Y, Y, b, z(0.3)),
        ]
        looks = ("machine_body", "machine_cab", "bucket")
    elif name == "pedestrian":
        parts = [_part(-0.3 * l, 0.3 * l, -0.36 * w, 0.36 * w, b, z(0.86)),
                 _part(-0.15 * l, 0.15 * l, -0.15 * w, 0.15 * w, z(0.86), top)]
        looks = ("person", "head")
    elif name in ("motorcycle", "bicycle"):
        thin = 0.45 if name == "motorcycle" else 0.25
        frame_top = z(0.6) if with_rider else top
        parts = [_part(-X, X, -thin * w, thin * w, b, frame_top)]
        looks = (f"{name}_frame",)
        if with_rider:
            parts.append(_part(-0.3 * l, 0.1 * l, -min(Y, 0.25), min(Y, 0.25), z(0.35), top))
            looks += ("rider",)
    elif name == "traffic_cone":
        parts = [
            _part(-X, X, -Y, Y, b, z(0.07)),
            _part(-0.3 * l, 0.3 * l, -0.3 * w, 0.3 * w, z(0.07), z(0.6)),
            _part(-0.16 * l, 0.16 * l, -0.16 * w, 0.16 * w, z(0.6), top),
        ]
        looks = ("cone_base", "cone", "cone_tip")
    elif name == "barrier":
        parts, looks = [_part(-X, X, -Y, Y, b, top)], ("barrier",)
    else:
        raise ValueError(f"no shape for class {name!r}")
    return np.asarray(parts, dtype=np.float64), looks

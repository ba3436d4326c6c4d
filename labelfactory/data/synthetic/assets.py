"""Per-scene object assets: the parts of every actor (shape, LiDAR reflectivity) and their
textures, built once per scene and placed into each frame from the actors' GLOBAL boxes."""

from __future__ import annotations

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.data.synthetic.catalog import CLASS_SPECS
from labelfactory.data.synthetic.lidar import Parts
from labelfactory.data.synthetic.scene import SceneLayout
from labelfactory.data.synthetic.shapes import object_parts
from labelfactory.data.synthetic.textures import look_paint, object_paint, part_textures

#: Reflectivity of a look relative to its class (glass and tyres are dark to a LiDAR).
_LOOK_REFLECTIVITY = {"car_cabin": 0.35, "machine_cab": 0.45, "chassis": 0.5, "cone_base": 0.4, "head": 0.8}


class SceneAssets:
    """Parts table of a scene: ``local`` (M, 6) ``(cx, cy, cz, l, w, h)`` in the object frame,
    ``owner`` (M,) actor index, ``looks`` (M,), ``reflectivity`` (M,) (0-255 scale)."""

    def __init__(self, layout: SceneLayout):
        a = layout.actors
        local, owner, looks, refl = [], [], [], []
        self._paint = []
        for i in range(len(a)):
            name = CLASSES[a.cls[i]]
            parts, part_looks = object_parts(name, a.size[i], bool(a.rider[i]))
            rng = np.random.default_rng([int(a.look_seed[i]), 0])
            self._paint.append(object_paint(name, rng))
            gain = CLASS_SPECS[name].reflectivity * rng.lognormal(0.0, 0.25)
            local.append(parts)
            owner += [i] * len(parts)
            looks += list(part_looks)
            refl += [gain * _LOOK_REFLECTIVITY.get(look, 1.0) for look in part_looks]
        self.local = np.concatenate(local) if local else np.zeros((0, 6))
        self.owner = np.asarray(owner, dtype=np.int64)
        self.looks = tuple(looks)
        self.reflectivity = np.asarray(refl, dtype=np.float64)
        self._seeds = a.look_seed
        self._textures: dict[int, dict[str, np.ndarray]] = {}

    def place(self, boxes: np.ndarray, active: np.ndarray) -> tuple[Parts, np.ndarray]:
        """GLOBAL parts of the ``active`` (N,) actors given their GLOBAL boxes (N, 7).

        Returns the :class:`~labelfactory.data.synthetic.lidar.Parts` and the part ids (M',)
        into this table (for :meth:`textures`)."""
        ids = np.flatnonzero(active[self.owner])
        b = boxes[self.owner[ids]]
        loc = self.local[ids]
        c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
        centre = b[:, :3] + np.stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1], loc[:, 2]], axis=-1)
        parts = Parts(centre, loc[:, 3:6] / 2, b[:, 6].copy(), self.owner[ids], self.reflectivity[ids])
        return parts, ids

    def textures(self, part_id: int) -> dict[str, np.ndarray]:
        """Face textures of part ``part_id`` (painted on first use, then cached)."""
        tex = self._textures.get(part_id)
        if tex is None:
            actor = int(self.owner[part_id])
            rng = np.random.default_rng([int(self._seeds[actor]), 1 + part_id])
            look = self.looks[part_id]
            paint = look_paint(look, self._paint[actor], rng)
            tex = part_textures(look, self.local[part_id, 3:6], rng, paint)
            self._textures[part_id] = tex
        return tex

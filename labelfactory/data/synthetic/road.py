"""The static world of a scene: a road (straight or a circular arc), the ground height field and
the ground map (colour + LiDAR material raster) both sensors see.

Road coordinates: ``s`` metres along the centreline from the road origin, ``d`` metres to the
left of it (right-hand traffic: the ego direction ``+s`` uses ``d < 0``). The cross-section,
by ``|d|``: two 3.6 m lanes per direction up to :data:`ROAD_HALF`, a parking strip up to
:data:`KERB`, a sidewalk up to :data:`SIDEWALK_OUTER`, then off-road ground (grass and lots).

All positions are in the GLOBAL frame (x, y metres; z up, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LANE_WIDTH = 3.6
ROAD_HALF = 2 * LANE_WIDTH
KERB = 10.2
SIDEWALK_OUTER = 14.7
OFFROAD_START = 15.2
#: Ground materials, index = value of :attr:`GroundMap.material`.
MATERIALS: tuple[str, ...] = ("asphalt", "marking", "kerb", "sidewalk", "grass", "lot")
_STRAIGHT = 1e-6  # |curvature| below this is a straight road, 1/m


@dataclass(frozen=True)
class Road:
    """Centreline starting at ``origin`` (2,) with ``heading`` (rad) and constant ``curvature`` (1/m,
    positive turns left)."""

    origin: np.ndarray
    heading: float
    curvature: float

    def centre(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points (N, 2) and headings (N,) at arc lengths ``s`` (N,)."""
        s = np.asarray(s, dtype=np.float64)
        a = self.curvature * s
        # (sin(h0 + a) - sin h0) / k and (cos h0 - cos(h0 + a)) / k, stable as k -> 0.
        along = s * np.sinc(a / np.pi)
        across = s * np.sin(a / 2) * np.sinc(a / (2 * np.pi))
        c, sn = np.cos(self.heading), np.sin(self.heading)
        xy = self.origin + np.stack([along * c - across * sn, along * sn + across * c], axis=-1)
        return xy, self.heading + a

    def to_global(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global points (N, 2) and road headings (N,) of road coordinates ``s``, ``d`` (N,)."""
        xy, heading = self.centre(s)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        return xy + np.asarray(d, dtype=np.float64)[..., None] * normal, heading

    def to_road(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates ``(s, d)`` of global points ``xy`` (..., 2); dtype follows ``xy``."""
        dt = xy.dtype if xy.dtype in (np.float32, np.float64) else np.float64
        c, sn = np.cos(self.heading), np.sin(self.heading)
        rel_x = xy[..., 0] - dt.type(self.origin[0])
        rel_y = xy[..., 1] - dt.type(self.origin[1])
        u = rel_x * dt.type(c) + rel_y * dt.type(sn)  # along the initial heading
        v = -rel_x * dt.type(sn) + rel_y * dt.type(c)  # left of it
        k = self.curvature
        if abs(k) < _STRAIGHT:
            return u, v
        r = 1.0 / k  # signed radius; the centre of the circle is at (0, r) in (u, v)
        dv = v - dt.type(r)
        rho = np.sqrt(u * u + dv * dv)
        s = np.arctan2(u * dt.type(np.sign(k)), -dv * dt.type(np.sign(k))) * dt.type(r)
        return s, dt.type(np.sign(k)) * (dt.type(abs(r)) - rho)


@dataclass(frozen=True)
class Ground:
    """Height field ``z(p) = z0 + grad . (p - origin) + sum_k amp_k sin(wave_k . (p - origin) + phase_k)``.

    ``origin`` (2,), ``grad`` (2,) the mean slope (dimensionless), ``amp`` (K,) metres,
    ``wave`` (K, 2) rad/m, ``phase`` (K,) rad.
    """

    origin: np.ndarray
    z0: float
    grad: np.ndarray
    amp: np.ndarray
    wave: np.ndarray
    phase: np.ndarray

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground z (...,) at global ``xy`` (..., 2)."""
        rel = np.asarray(xy, dtype=np.float64) - self.origin
        return self.z0 + rel @ self.grad + np.sin(rel @ self.wave.T + self.phase) @ self.amp

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """dz/dx, dz/dy (..., 2) at global ``xy`` (..., 2)."""
        rel = np.asarray(xy, dtype=np.float64) - self.origin
        return self.grad + (np.cos(rel @ self.wave.T + self.phase) * self.amp) @ self.wave

    def height_and_gradient(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`height` (N,) and :meth:`gradient` (N, 2) at global ``xy`` (N, 2), sharing the trigonometry."""
        rel = np.asarray(xy, dtype=np.float64) - self.origin
        phase = rel @ self.wave.T + self.phase
        return self.z0 + rel @ self.grad + np.sin(phase) @ self.amp, self.grad + (np.cos(phase) * self.amp) @ self.wave

    def intersect(self, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> np.ndarray:
        """Distance along unit rays ``origin`` (3,) + t ``dirs`` (R, 3) to the ground; inf for no hit.

        Newton iterations on ``f(t) = o_z + t d_z - z(o_xy + t d_xy)`` from the flat-ground
        solution; rays that do not converge to 5 mm within ``max_range`` count as no hit.
        """
        t = np.full(dirs.shape[0], np.inf)
        down = np.flatnonzero(dirs[:, 2] < -1e-3)
        if down.size == 0:
            return t
        d = dirs[down]
        tt = np.minimum((origin[2] - self.height(origin[:2])) / -d[:, 2], 2.0 * max_range)
        for _ in range(3):
            z, grad = self.height_and_gradient(origin[:2] + tt[:, None] * d[:, :2])
            f = origin[2] + tt * d[:, 2] - z
            slope = np.minimum(d[:, 2] - np.einsum("ij,ij->i", grad, d[:, :2]), -1e-3)
            tt = np.clip(tt - f / slope, 0.0, 2.0 * max_range)
        p = origin[:2] + tt[:, None] * d[:, :2]
        ok = (np.abs(origin[2] + tt * d[:, 2] - self.height(p)) < 5e-3) & (tt > 0) & (tt <= max_range)
        t[down[ok]] = tt[ok]
        return t

    def plane_near(self, centre: np.ndarray, radius: float = 40.0) -> np.ndarray:
        """Least-squares plane ``z = a x + b y + c`` over a disc around global ``centre`` (2,): (a, b, c)."""
        g = np.linspace(-radius, radius, 9)
        gx, gy = np.meshgrid(g, g)
        keep = gx**2 + gy**2 <= radius**2
        xy = np.stack([gx[keep], gy[keep]], axis=-1) + centre
        A = np.column_stack([xy, np.ones(len(xy))])
        coef, *_ = np.linalg.lstsq(A, self.height(xy), rcond=None)
        return coef


@dataclass(frozen=True)
class GroundMap:
    """Ground colour and material rasters aligned with the road's initial heading.

    Texel ``(row v, col u)`` has its centre at ``texel_to_global @ (u, v, 1)``. ``rgb`` (H, W, 3)
    uint8 (BGR, OpenCV order); ``material`` (H, W) uint8 index into :data:`MATERIALS`.
    """

    rgb: np.ndarray
    material: np.ndarray
    texel_to_global: np.ndarray  # (3, 3) affine

    def material_at(self, xy: np.ndarray) -> np.ndarray:
        """Material index (N,) of global points ``xy`` (N, 2); outside the map: grass."""
        inv = np.linalg.inv(self.texel_to_global)
        uv = xy @ inv[:2, :2].T + inv[:2, 2]
        col, row = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        h, w = self.material.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        out = np.full(len(xy), MATERIALS.index("grass"), dtype=np.uint8)
        out[inside] = self.material[row[inside], col[inside]]
        return out


#: Paint classes of the ground map: (BGR colour, material) per id.
_PAINT: tuple[tuple[str, tuple[int, int, int], str], ...] = (
    ("lane", (66, 68, 70), "asphalt"),
    ("parking", (74, 76, 78), "asphalt"),
    ("white", (222, 225, 228), "marking"),
    ("yellow", (40, 180, 220), "marking"),
    ("kerb", (182, 186, 188), "kerb"),
    ("sidewalk", (158, 163, 166), "sidewalk"),
    ("joint", (128, 132, 135), "sidewalk"),
    ("grass", (62, 112, 82), "grass"),
    ("lot", (92, 95, 97), "lot"),
    ("divider", (66, 68, 70), "asphalt"),  # dashed lane divider, resolved per texel
)
_ID = {name: i for i, (name, _, _) in enumerate(_PAINT)}
_COLOUR = np.array([c for _, c, _ in _PAINT], dtype=np.uint8)
_MATERIAL = np.array([MATERIALS.index(m) for _, _, m in _PAINT], dtype=np.uint8)
_BIN = 0.05  # metres per cross-section bin


def _cross_section() -> np.ndarray:
    """Paint id per 5 cm bin of ``|d|`` (lines, lanes, parking strip, kerb, sidewalk, off-road)."""
    ad = (np.arange(int(SIDEWALK_OUTER / _BIN) + 2) + 0.5) * _BIN
    ids = np.full(ad.shape, _ID["grass"], dtype=np.uint8)
    ids[ad < SIDEWALK_OUTER] = _ID["sidewalk"]
    ids[ad < KERB + 0.15] = _ID["kerb"]
    ids[ad < KERB - 0.15] = _ID["parking"]
    ids[ad < ROAD_HALF] = _ID["lane"]
    ids[np.abs(ad - (ROAD_HALF - 0.25)) < 0.08] = _ID["white"]
    ids[np.abs(ad - LANE_WIDTH) < 0.08] = _ID["divider"]
    ids[(ad > 0.05) & (ad < 0.25)] = _ID["yellow"]  # double centre line, 20 cm each
    return ids


_PROFILE = _cross_section()


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Smooth noise in about [-1, 1] of ``shape`` with features about ``cell`` texels wide (float32)."""
    coarse = rng.random((shape[0] // cell + 2, shape[1] // cell + 2), dtype=np.float32) * np.float32(2.0) - np.float32(1.0)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _periodic(values: np.ndarray, period: float, duty: float) -> np.ndarray:
    """``values mod period < duty`` (values in metres), via floor (faster than np.mod)."""
    x = values * np.float32(1.0 / period)
    return (x - np.floor(x)) < np.float32(duty / period)


def build_ground_map(road: Road, s_range: tuple[float, float], half_width: float, crosswalk_s: float,
                     rng: np.random.Generator, max_texels: int = 2_000_000) -> GroundMap:
    """Paint lanes, markings, parking strip, kerb, sidewalk tiles and off-road grass/lots.

    Covers road coordinates ``s_range`` x ``[-half_width, half_width]`` (metres) in a raster
    rotated to the road's initial heading, at 0.1 m/texel or coarser to stay under ``max_texels``
    (up to three times that for long scenes, > 40 000 m² of raster).
    """
    xy, _ = road.to_global(np.linspace(*s_range, 64).repeat(3), np.tile([-half_width, 0.0, half_width], 64))
    c, sn = np.cos(road.heading), np.sin(road.heading)
    rot = np.array([[c, -sn], [sn, c]])
    local = (xy - road.origin) @ rot  # into the road-aligned frame
    lo, hi = local.min(axis=0) - 1.0, local.max(axis=0) + 1.0
    area = float(np.prod(hi - lo))
    res = max(0.1, np.sqrt(area / (max_texels * np.clip(area / 40_000.0, 1.0, 3.0))))
    w, h = int(np.ceil((hi[0] - lo[0]) / res)), int(np.ceil((hi[1] - lo[1]) / res))
    A = np.eye(3)
    A[:2, :2] = rot * res
    A[:2, 2] = road.origin + rot @ (lo + 0.5 * res)
    u = np.arange(w, dtype=np.float32)
    v = np.arange(h, dtype=np.float32)[:, None]
    pts = np.empty((h, w, 2), dtype=np.float32)
    pts[..., 0] = np.float32(A[0, 0]) * u + np.float32(A[0, 1]) * v + np.float32(A[0, 2])
    pts[..., 1] = np.float32(A[1, 0]) * u + np.float32(A[1, 1]) * v + np.float32(A[1, 2])
    s, d = road.to_road(pts)
    s, d = s.ravel(), d.ravel()
    ad = np.abs(d)
    ids = _PROFILE[np.minimum((ad * np.float32(1.0 / _BIN)).astype(np.int32), len(_PROFILE) - 1)]

    def where(name: str) -> np.ndarray:
        return np.flatnonzero(ids == _ID[name])

    div = where("divider")
    ids[div] = np.where(_periodic(s[div], 9.0, 3.0), _ID["white"], _ID["lane"])
    park = where("parking")
    ids[park[_periodic(s[park], 6.5, 0.15)]] = _ID["white"]
    walk = where("sidewalk")
    ids[walk[_periodic(s[walk], 1.5, 0.05) | _periodic(ad[walk] - KERB, 1.5, 0.05)]] = _ID["joint"]
    cross = np.flatnonzero((np.abs(s - crosswalk_s) < 2.0) & (ad < ROAD_HALF - 0.5))
    ids[cross[_periodic(d[cross], 1.2, 0.6)]] = _ID["white"]
    grass = where("grass")
    lots = cv2.resize((rng.random((h // 250 + 2, w // 250 + 2)) < 0.4).astype(np.uint8), (w, h),
                      interpolation=cv2.INTER_NEAREST).ravel()
    ids[grass[lots[grass] > 0]] = _ID["lot"]
    ids = ids.reshape(h, w)

    grain = 128.0 + 16.0 * _value_noise(rng, (h, w), max(2, int(2.0 / res))) + 7.0 * _value_noise(rng, (h, w), 2)
    grain = cv2.merge([grain.astype(np.uint8)] * 3)
    rgb = cv2.multiply(_COLOUR[ids], grain, scale=1.0 / 128.0)
    return GroundMap(rgb, _MATERIAL[ids], A)

"""A spinning 32-beam LiDAR ray-cast against the ground height field and every object part.

Beam model (HDL-32E-like, as nuScenes' LIDAR_TOP): :data:`N_BEAMS` elevations evenly spaced in
:data:`ELEVATION_RANGE` (ring 0 = lowest), :data:`N_COLUMNS` firings per revolution with a
random start angle per sweep, returns between :data:`MIN_RANGE` and ``MAX_RANGE``. Each return
gets range noise (normal, clipped below the surface inset of the shapes so object returns stay
inside their GT box), ground roughness, a range- and reflectivity-dependent dropout, and an
intensity ``reflectivity * (0.5 + 0.5 cos(incidence)) * lognormal`` in [0, 255] (integers, as
nuScenes stores them).

Rays are intersected with the parts (yaw-only boxes, GLOBAL frame) by the slab method, vectorised
over (ray, part) pairs; a part is only tested against the rays inside its azimuth/elevation
window, so the cost scales with the parts' angular size, not rays x parts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelfactory.data.synthetic.catalog import GROUND_REFLECTIVITY
from labelfactory.data.synthetic.road import MATERIALS, Ground, GroundMap
from labelfactory.data.synthetic.scene import MAX_RANGE

N_BEAMS = 32
N_COLUMNS = 1084
ELEVATION_RANGE = (np.radians(-30.67), np.radians(10.67))
ELEVATIONS = np.linspace(*ELEVATION_RANGE, N_BEAMS)
MIN_RANGE = 1.0
RANGE_NOISE = 0.012  # metres, 1 sigma
RANGE_NOISE_CLIP = 0.03  # metres; < shapes.INSET
GROUND_ROUGHNESS = 0.008  # metres, 1 sigma
GROUND_ROUGHNESS_CLIP = 0.02  # metres; + vertical noise < scene.CLEARANCE
_GROUND_REFL = np.array([GROUND_REFLECTIVITY[m] for m in MATERIALS])


@dataclass(frozen=True)
class Parts:
    """Object parts of a frame in the GLOBAL frame, (M,) rows: ``centre`` (M, 3), ``half`` (M, 3)
    half extents along the part's (l, w, h) axes, ``yaw`` (M,), ``owner`` (M,) actor index,
    ``reflectivity`` (M,) on the 0-255 scale."""

    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    owner: np.ndarray
    reflectivity: np.ndarray


@dataclass(frozen=True)
class Scan:
    """``points`` (P, 5) float32 in the LIDAR frame: x, y, z (m), intensity (0-255), ring;
    ``owner`` (P,) the actor each point lies on, -1 for ground."""

    points: np.ndarray
    owner: np.ndarray


def beam_directions(start_azimuth: float) -> np.ndarray:
    """Unit ray directions in the LIDAR frame, (N_COLUMNS * N_BEAMS, 3), firing order
    (column-major: all beams of a column, then the next column)."""
    az = start_azimuth + np.arange(N_COLUMNS) * (2 * np.pi / N_COLUMNS)
    ce, se = np.cos(ELEVATIONS), np.sin(ELEVATIONS)
    dirs = np.empty((N_COLUMNS, N_BEAMS, 3))
    dirs[..., 0] = np.cos(az)[:, None] * ce
    dirs[..., 1] = np.sin(az)[:, None] * ce
    dirs[..., 2] = se
    return dirs.reshape(-1, 3)


def _candidate_pairs(parts: Parts, lidar2global: np.ndarray, start_azimuth: float) -> tuple[np.ndarray, np.ndarray]:
    """(ray index, part index) pairs whose ray lies in the part's angular window (conservative)."""
    global2lidar_R = lidar2global[:3, :3].T
    origin = lidar2global[:3, 3]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    c, s = np.cos(parts.yaw), np.sin(parts.yaw)
    local = signs[None] * parts.half[:, None, :]  # (M, 8, 3)
    corners = np.stack([c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                        s[:, None] * local[..., 0] + c[:, None] * local[..., 1], local[..., 2]], axis=-1)
    corners = (corners + parts.centre[:, None, :] - origin) @ global2lidar_R.T  # lidar frame (M, 8, 3)
    centre = (parts.centre - origin) @ global2lidar_R.T
    radius = np.linalg.norm(parts.half[:, :2], axis=1)
    dist = np.hypot(centre[:, 0], centre[:, 1])
    az_c = np.arctan2(centre[:, 1], centre[:, 0])
    rel = (np.arctan2(corners[..., 1], corners[..., 0]) - az_c[:, None] + np.pi) % (2 * np.pi) - np.pi
    step = 2 * np.pi / N_COLUMNS
    col_lo = np.floor((az_c + rel.min(axis=1) - start_azimuth) / step).astype(np.int64) - 1
    col_hi = np.ceil((az_c + rel.max(axis=1) - start_azimuth) / step).astype(np.int64) + 1
    surround = dist <= radius + 0.05  # sensor inside the part's circle: every column
    r_min = np.maximum(dist - radius, 0.05)
    r_max = dist + radius
    z_lo, z_hi = corners[..., 2].min(axis=1), corners[..., 2].max(axis=1)
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, r_min, r_max)) - 1e-3
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, r_min, r_max)) + 1e-3
    beam_lo = np.searchsorted(ELEVATIONS, el_lo)
    beam_hi = np.searchsorted(ELEVATIONS, el_hi, side="right")
    reachable = (dist - radius < MAX_RANGE) & (beam_hi > beam_lo)
    rays, owners = [], []
    for m in np.flatnonzero(reachable):
        cols = np.arange(N_COLUMNS) if surround[m] else np.arange(col_lo[m], col_hi[m] + 1) % N_COLUMNS
        ids = (cols[:, None] * N_BEAMS + np.arange(beam_lo[m], beam_hi[m])[None, :]).ravel()
        rays.append(ids)
        owners.append(np.full(ids.size, m))
    if not rays:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rays), np.concatenate(owners)


def _slab(parts: Parts, origin: np.ndarray, dirs: np.ndarray, part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance (K,) (inf = miss) and hit-face incidence cosine (K,) of ray/part pairs."""
    c, s = np.cos(parts.yaw[part]), np.sin(parts.yaw[part])
    rel = origin - parts.centre[part]
    o = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=-1)
    d = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], axis=-1)
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    inv = 1.0 / d
    h = parts.half[part]
    t1, t2 = (-h - o) * inv, (h - o) * inv
    near = np.minimum(t1, t2)
    t_near, t_far = near.max(axis=1), np.maximum(t1, t2).min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    face = near.argmax(axis=1)
    cos = np.abs(np.take_along_axis(d, face[:, None], axis=1)[:, 0])
    return np.where(hit, t_near, np.inf), cos


def scan(rng: np.random.Generator, lidar2global: np.ndarray, parts: Parts, ground: Ground, ground_map: GroundMap) -> Scan:
    """One sweep from the LiDAR at ``lidar2global`` (4, 4). See the module docstring."""
    start = rng.uniform(-np.pi, np.pi)
    dirs_l = beam_directions(start)
    R, origin = lidar2global[:3, :3], lidar2global[:3, 3]
    dirs_g = dirs_l @ R.T
    t = ground.intersect(origin, dirs_g, MAX_RANGE)
    owner = np.full(len(t), -1, dtype=np.int64)
    cos = np.abs(dirs_g[:, 2])  # ground incidence (flat-ground approximation)
    refl = np.zeros(len(t))

    ray, part = _candidate_pairs(parts, lidar2global, start)
    if ray.size:
        t_part, cos_part = _slab(parts, origin, dirs_g[ray], part)
        best = np.full(len(t), np.inf)
        np.minimum.at(best, ray, t_part)
        win = np.isfinite(t_part) & (t_part == best[ray]) & (t_part < t[ray])
        t[ray[win]] = t_part[win]
        owner[ray[win]] = parts.owner[part[win]]
        cos[ray[win]] = cos_part[win]
        refl[ray[win]] = parts.reflectivity[part[win]]

    valid = np.flatnonzero((t >= MIN_RANGE) & (t <= MAX_RANGE))
    t, owner, cos, refl, dirs_l = t[valid], owner[valid], cos[valid], refl[valid], dirs_l[valid]
    is_ground = owner < 0
    hit_xy = origin[:2] + t[is_ground, None] * dirs_g[valid[is_ground], :2]
    refl[is_ground] = _GROUND_REFL[ground_map.material_at(hit_xy)]
    intensity = np.clip(np.rint(refl * (0.5 + 0.5 * cos) * rng.lognormal(0.0, 0.3, len(t))), 0, 255)
    p_drop = 0.015 + 0.25 * (t / MAX_RANGE) ** 2 * (1.0 - 0.7 * np.minimum(intensity / 100.0, 1.0))
    keep = rng.random(len(t)) >= p_drop

    noise = np.clip(rng.normal(0.0, RANGE_NOISE, len(t)), -RANGE_NOISE_CLIP, RANGE_NOISE_CLIP)
    xyz = (t + noise)[:, None] * dirs_l
    rough = np.clip(rng.normal(0.0, GROUND_ROUGHNESS, int(is_ground.sum())), -GROUND_ROUGHNESS_CLIP, GROUND_ROUGHNESS_CLIP)
    xyz[is_ground] += rough[:, None] * R[2]  # global +z expressed in the lidar frame
    ring = valid % N_BEAMS
    points = np.column_stack([xyz, intensity, ring]).astype(np.float32)[keep]
    return Scan(points, owner[keep])

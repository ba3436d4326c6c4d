"""Scene layout and motion: a road, an ego trajectory and persistent objects (nuScenes instances).

A scene is sampled once (:func:`sample_scene`) and then stepped at the keyframe rate
(:func:`simulate`), so the frames of a scene are consecutive 2 Hz samples in which objects keep
their identity and move. Objects live in road coordinates ``(s, d)`` (see
:mod:`labelfactory.data.synthetic.road`) and are placed by zone:

* ``lane``: vehicles and cycles moving with their lane's flow (the ego lane moves at ego speed),
* ``parking``: parked vehicles along the kerb, ``kerb``: parked cycles on the sidewalk edge,
* ``sidewalk``: pedestrians walking in two bands per side or standing, ``edge``: rows of cones
  and barriers in the parking strip, ``offroad``: parked/standing objects on grass and lots.

No two GT boxes overlap in BEV (closer than :data:`GAP`) in any frame, nor overlap the ego car:
a mover whose swept box would hit another object stays where it is for that step (it queues).
Boxes are GLOBAL ``(x, y, z, l, w, h, yaw)`` (box convention of ``labelfactory.geometry.boxes``)
with the bottom :data:`CLEARANCE` above the highest ground under the footprint.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.data.synthetic.catalog import CLASS_SPECS, SIZE_CLIP
from labelfactory.data.synthetic.road import (
    KERB, LANE_WIDTH, OFFROAD_START, SIDEWALK_OUTER, Ground, GroundMap, Road, build_ground_map,
)
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.geometry.iou import bev_overlap_area

#: Keyframe interval, seconds (nuScenes samples are 2 Hz).
DT = 0.5
#: LiDAR range and annotation radius, metres.
MAX_RANGE = 70.0
#: Road length placed around the ego trajectory, metres each way.
VIEW_MARGIN = 80.0
#: Minimum BEV gap between objects, metres.
GAP = 0.2
#: Box bottom above the highest ground point under the footprint, metres.
CLEARANCE = 0.04
#: Ego car (Renault Zoe-like) (l, w, h) and its box centre ahead of the ego origin (rear axle), metres.
EGO_SIZE = (4.1, 1.8, 1.6)
EGO_CENTRE_AHEAD = 1.3
#: Lane centres ``d`` (metres); negative = ego direction (+s).
LANES = (-1.5 * LANE_WIDTH, -0.5 * LANE_WIDTH, 0.5 * LANE_WIDTH, 1.5 * LANE_WIDTH)
WALK_BANDS = (KERB + 1.5, KERB + 3.0)
# 5 x 5 footprint samples (fractions of l, w) for the highest ground under a box.
_FOOT_L, _FOOT_W = (g.ravel() for g in np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5)))


@dataclass
class Actors:
    """Objects of a scene, struct of arrays (N,). ``speed`` is m/s along ``+s`` (signed);
    ``mobile`` marks objects that may move (lane traffic, walkers)."""

    cls: np.ndarray
    size: np.ndarray
    s: np.ndarray
    d: np.ndarray
    yaw_rel: np.ndarray
    speed: np.ndarray
    mobile: np.ndarray
    rider: np.ndarray
    zone: np.ndarray
    look_seed: np.ndarray

    def __len__(self) -> int:
        return len(self.cls)


@dataclass(frozen=True)
class SceneLayout:
    """Everything that is fixed over a scene. ``sun`` (3,) unit vector towards the sun (global);
    ``sky`` (2, 3) BGR colours at the zenith and at the horizon. The ground map is painted on
    first access (layout statistics do not need it)."""

    road: Road
    ground: Ground
    ego_lane: float
    ego_speed: float
    n_frames: int
    actors: Actors
    sun: np.ndarray
    sky: np.ndarray
    map_args: tuple  # (s_range, half_width, crosswalk_s, seed) of build_ground_map

    @cached_property
    def ground_map(self) -> GroundMap:
        s_range, half_width, crosswalk_s, seed = self.map_args
        return build_ground_map(self.road, s_range, half_width, crosswalk_s, np.random.default_rng(seed))


@dataclass(frozen=True)
class FrameState:
    """One keyframe of a scene: ``ego2global`` (4, 4), ``boxes`` (N, 7) GLOBAL boxes of all actors,
    ``moving`` (N,) bool (moved since the previous frame, or towards the next one for frame 0),
    ``annotated`` (N,) bool (can be hit by the LiDAR: within :data:`MAX_RANGE`), ``arc`` (N,) the
    actors' road positions ``s`` in metres (``boxes`` is :func:`actor_boxes` of them)."""

    index: int
    ego2global: np.ndarray
    boxes: np.ndarray
    moving: np.ndarray
    annotated: np.ndarray
    arc: np.ndarray


# ------------------------------------------------------------------------------------ sampling


def sample_sizes(rng: np.random.Generator, name: str, n: int) -> np.ndarray:
    """(n, 3) sizes ``(l, w, h)`` of class ``name``: normal around the class mean, clipped."""
    spec = CLASS_SPECS[name]
    mean, std = np.array(spec.size_mean), np.array(spec.size_std)
    return np.clip(rng.normal(mean, std, (n, 3)), mean * (1 - SIZE_CLIP), mean * (1 + SIZE_CLIP))


def _mover_span(speed: float, ego_speed: float, duration: float) -> tuple[float, float]:
    """Initial ``s`` interval of a mover that comes within :data:`VIEW_MARGIN` of the ego."""
    drift = (speed - ego_speed) * duration
    return -VIEW_MARGIN - max(0.0, drift), VIEW_MARGIN - min(0.0, drift)


class _Placer:
    """Accepts candidate objects that keep :data:`GAP` to everything placed so far (and the ego)."""

    def __init__(self, road: Road, ego_box: np.ndarray, capacity: int, walk_speed: np.ndarray):
        self.road = road
        self.walk_speed = walk_speed  # m/s of the two sidewalk bands
        self.boxes = np.zeros((capacity + 1, 7))
        self.boxes[0] = ego_box
        self.n = 1
        self.rows: list[tuple] = []

    def box(self, s: float, d: float, yaw_rel: float, size: np.ndarray) -> np.ndarray:
        xy, heading = self.road.to_global(np.array([s]), np.array([d]))
        return np.array([xy[0, 0], xy[0, 1], 0.0, size[0] + GAP, size[1] + GAP, 1.0, heading[0] + yaw_rel])

    def try_add(self, cls: str, size, s, d, yaw_rel, speed, mobile, rider, zone) -> bool:
        cand = self.box(s, d, yaw_rel, size)
        if self.n == len(self.boxes):
            return False
        if np.any(bev_overlap_area(cand[None], self.boxes[: self.n])[0] > 0):
            return False
        self.boxes[self.n] = cand
        self.n += 1
        self.rows.append((CLASSES.index(cls), size, s, d, yaw_rel, speed, mobile, rider, zone))
        return True


def _place_lanes(rng, placer, lane_speed, ego_lane, ego_speed, duration):
    for name in ("bus", "truck", "car", "motorcycle", "bicycle"):
        spec = CLASS_SPECS[name]
        for lane, d in enumerate(LANES):
            direction = 1.0 if d < 0 else -1.0
            if name == "bicycle" and (abs(d) < LANE_WIDTH or d == ego_lane):
                continue  # cycles ride the outer lanes, never in front of the ego
            speed = lane_speed[lane] if name != "bicycle" else direction * rng.uniform(3.0, 7.0)
            lo, hi = _mover_span(speed, ego_speed, duration)
            lanes = 2 if name == "bicycle" else 4
            n = rng.poisson(spec.density * spec.zones.get("lane", 0.0) / lanes * (hi - lo) / 100.0)
            for size in sample_sizes(rng, name, n):
                for _ in range(4):
                    if placer.try_add(name, size, rng.uniform(lo, hi), d, 0.0 if direction > 0 else np.pi,
                                      speed, True, name in ("bicycle", "motorcycle"), "lane"):
                        break


def _place_static(rng, placer, name, zone, n, s_lo, s_hi, d_max):
    spec = CLASS_SPECS[name]
    for size in sample_sizes(rng, name, n):
        for _ in range(6):
            side = rng.choice([-1.0, 1.0])
            s = rng.uniform(s_lo, s_hi)
            mobile, speed, yaw_rel = False, 0.0, rng.uniform(-np.pi, np.pi)
            if zone == "parking":
                d = side * (KERB - size[1] / 2 - 0.15)
                yaw_rel = (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
            elif zone == "kerb":
                d = side * (KERB + 0.45)
                yaw_rel = rng.choice([0.0, np.pi]) + rng.normal(0, 0.1)
            elif zone == "sidewalk":
                if rng.random() < 0.55:  # walkers: bands of one direction each
                    band = int(rng.integers(2))
                    d = side * WALK_BANDS[band]
                    direction = -side if band == 0 else side
                    speed, mobile, yaw_rel = direction * placer.walk_speed[band], True, 0.0 if direction > 0 else np.pi
                else:
                    d = side * rng.choice([KERB + 0.4, SIDEWALK_OUTER - 0.45])
            else:  # offroad
                d = side * rng.uniform(OFFROAD_START + 1.0, d_max - 2.0)
                if name == "pedestrian" and rng.random() < 0.4:
                    speed, mobile = rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.5), True
                    yaw_rel = 0.0 if speed > 0 else np.pi
            if placer.try_add(name, size, s, d, yaw_rel, speed, mobile, False, zone):
                break


def _place_rows(rng, placer, name, zone, n_rows, s_lo, s_hi, d_max):
    spec = CLASS_SPECS[name]
    for _ in range(n_rows):
        count = 1 + rng.poisson(spec.cluster - 1.0)
        size = sample_sizes(rng, name, 1)[0]
        side = rng.choice([-1.0, 1.0])
        d = side * (rng.uniform(7.7, KERB - 0.7) if zone == "edge" else rng.uniform(OFFROAD_START + 1.0, d_max - 2.0))
        barrier = name == "barrier"
        step = (size[1] if barrier else size[0]) + GAP + rng.uniform(0.1, 0.3 if barrier else 2.5)
        s0 = rng.uniform(s_lo, s_hi)
        for k in range(count):
            member = size * rng.normal(1.0, 0.02, 3)
            yaw_rel = np.pi / 2 + rng.normal(0, 0.03) if barrier else rng.uniform(-np.pi, np.pi)
            placer.try_add(name, member, s0 + k * step, d, yaw_rel, 0.0, False, False, zone)


def sample_scene(rng: np.random.Generator, n_frames: int) -> SceneLayout:
    """Sample a scene of ``n_frames`` keyframes (road, ego motion, objects, lighting)."""
    duration = DT * max(n_frames - 1, 0)
    ego_speed = 0.0 if rng.random() < 0.15 else float(rng.uniform(3.0, 12.0))
    s_hi = ego_speed * duration + VIEW_MARGIN
    span = s_hi + 2 * VIEW_MARGIN + 150.0
    curvature = 0.0 if rng.random() < 0.5 else float(rng.choice([-1, 1]) * rng.uniform(0.002, min(0.012, np.pi / span)))
    road = Road(rng.uniform(300.0, 1800.0, 2), float(rng.uniform(-np.pi, np.pi)), curvature)
    d_max = min(45.0, 0.6 / abs(curvature)) if curvature else 45.0
    ego_lane = LANES[1] if rng.random() < 0.7 else LANES[0]

    angle = rng.uniform(-np.pi, np.pi, 3)
    wavelength = rng.uniform(40.0, 100.0, 2)
    ground = Ground(
        origin=road.origin.copy(),
        z0=float(rng.uniform(-1.0, 1.0)),
        grad=rng.uniform(0.0, 0.01) * np.array([np.cos(angle[0]), np.sin(angle[0])]),
        amp=rng.uniform(0.02, 0.05, 2),
        wave=(2 * np.pi / wavelength)[:, None] * np.stack([np.cos(angle[1:]), np.sin(angle[1:])], axis=-1),
        phase=rng.uniform(0, 2 * np.pi, 2),
    )
    map_args = ((-VIEW_MARGIN - 70.0, s_hi + 70.0), d_max + 15.0, float(rng.uniform(-40.0, s_hi - 40.0)),
                int(rng.integers(2**63)))

    ego = np.array([*road.to_global(np.array([EGO_CENTRE_AHEAD]), np.array([ego_lane]))[0][0], 0.0,
                    EGO_SIZE[0] + GAP, EGO_SIZE[1] + GAP, 1.0, road.heading])
    placer = _Placer(road, ego, capacity=20000, walk_speed=rng.uniform(1.0, 1.6, 2))
    # lane flow, m/s along +s: the ego lane moves with the ego; a fifth of the other lanes stand still
    lane_speed = [ego_speed if d == ego_lane else np.sign(-d) * (0.0 if rng.random() < 0.2 else rng.uniform(4.0, 14.0))
                  for d in LANES]
    _place_lanes(rng, placer, lane_speed, ego_lane, ego_speed, duration)
    s_lo = -VIEW_MARGIN
    length = s_hi - s_lo
    for name in ("barrier", "traffic_cone"):
        spec = CLASS_SPECS[name]
        for zone, weight in spec.zones.items():
            _place_rows(rng, placer, name, zone, rng.poisson(spec.density * weight / spec.cluster * length / 100.0),
                        s_lo, s_hi, d_max)
    by_area = sorted((n for n in CLASSES if not CLASS_SPECS[n].cluster),
                     key=lambda n: -np.prod(CLASS_SPECS[n].size_mean[:2]))  # big objects first
    for name in by_area:
        spec = CLASS_SPECS[name]
        for zone, weight in spec.zones.items():
            if zone == "lane":
                continue
            n = rng.poisson(spec.density * weight * length / 100.0)
            _place_static(rng, placer, name, zone, n, s_lo, s_hi, d_max)

    rows = placer.rows
    actors = Actors(
        cls=np.array([r[0] for r in rows], dtype=np.int64),
        size=np.array([r[1] for r in rows], dtype=np.float64).reshape(-1, 3),
        s=np.array([r[2] for r in rows], dtype=np.float64),
        d=np.array([r[3] for r in rows], dtype=np.float64),
        yaw_rel=np.array([r[4] for r in rows], dtype=np.float64),
        speed=np.array([r[5] for r in rows], dtype=np.float64),
        mobile=np.array([r[6] for r in rows], dtype=bool),
        rider=np.array([r[7] for r in rows], dtype=bool),
        zone=np.array([r[8] for r in rows], dtype=object),
        look_seed=rng.integers(0, 2**31, len(rows)),
    )
    sun_az, sun_el = rng.uniform(-np.pi, np.pi), rng.uniform(np.radians(25), np.radians(65))
    sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    skies = np.array([[[190, 130, 70], [235, 215, 195]],  # clear, hazy, overcast: (zenith, horizon) BGR
                      [[200, 170, 140], [230, 225, 220]],
                      [[175, 170, 165], [210, 208, 205]]], dtype=np.float64)
    sky = skies[rng.choice(3, p=[0.5, 0.3, 0.2])]
    return SceneLayout(road, ground, ego_lane, ego_speed, n_frames, actors, sun, sky, map_args)


# ---------------------------------------------------------------------------------- simulation


def actor_boxes(layout: SceneLayout, s: np.ndarray) -> np.ndarray:
    """GLOBAL GT boxes (N, 7) of the actors at arc positions ``s`` (N,)."""
    a = layout.actors
    xy, heading = layout.road.to_global(s, a.d)
    yaw = normalize_yaw(heading + a.yaw_rel)
    c, sn = np.cos(yaw), np.sin(yaw)
    lx, ly = a.size[:, :1] * _FOOT_L, a.size[:, 1:2] * _FOOT_W  # footprint samples (N, 25)
    px = xy[:, :1] + lx * c[:, None] - ly * sn[:, None]
    py = xy[:, 1:] + lx * sn[:, None] + ly * c[:, None]
    bottom = layout.ground.height(np.stack([px, py], axis=-1)).max(axis=1) + CLEARANCE
    return np.column_stack([xy, bottom + a.size[:, 2] / 2, a.size, yaw])


def ego_pose(layout: SceneLayout, t: float) -> np.ndarray:
    """ego2global (4, 4) at time ``t`` s: origin on the ground, z along the ground normal."""
    s = np.array([layout.ego_speed * t])
    xy, heading = layout.road.to_global(s, np.array([layout.ego_lane]))
    gx, gy = layout.ground.gradient(xy)[0]
    z_axis = np.array([-gx, -gy, 1.0]) / np.sqrt(gx * gx + gy * gy + 1.0)
    x_axis = np.array([np.cos(heading[0]), np.sin(heading[0]), 0.0])
    x_axis -= z_axis * (x_axis @ z_axis)
    x_axis /= np.linalg.norm(x_axis)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    T[:3, 3] = [xy[0, 0], xy[0, 1], layout.ground.height(xy)[0]]
    return T


def ego_box(ego2global: np.ndarray) -> np.ndarray:
    """GLOBAL box (7,) of the ego car at pose ``ego2global`` (4, 4)."""
    T = ego2global
    centre = T[:2, :3] @ [EGO_CENTRE_AHEAD, 0.0, 0.0] + T[:2, 3]
    return np.array([*centre, T[2, 3] + EGO_SIZE[2] / 2, *EGO_SIZE, np.arctan2(T[1, 0], T[0, 0])])


def _occupancy(boxes: np.ndarray, prev: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """BEV boxes (grown by GAP) covering each box's motion from ``prev`` (swept along the heading)."""
    occ = boxes.copy()
    occ[moving, :2] = 0.5 * (boxes[moving, :2] + prev[moving, :2])
    occ[moving, 3] += np.hypot(*(boxes[moving, :2] - prev[moving, :2]).T)
    occ[:, 3:5] += GAP
    return occ


def _step(layout: SceneLayout, s: np.ndarray, prev_boxes: np.ndarray, ego: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Advance movers by one keyframe; movers that would collide keep their position (queue)."""
    a = layout.actors
    proposal = s + a.speed * DT
    trying = a.mobile & (a.speed != 0)
    ego_now, ego_prev = ego
    while True:
        new = np.where(trying, proposal, s)
        boxes = np.vstack([actor_boxes(layout, new), ego_now])
        prev = np.vstack([prev_boxes, ego_prev])
        moving = np.append(trying, True)
        occ = _occupancy(boxes, prev, moving)
        area = bev_overlap_area(occ, occ)
        np.fill_diagonal(area, 0.0)
        i, j = np.nonzero(np.triu(area) > 0)
        keep = moving[i] | moving[j]
        i, j = i[keep], j[keep]
        if i.size == 0:
            return new
        step = boxes[:, :2] - prev[:, :2]
        towards = np.einsum("ij,ij->i", boxes[j, :2] - boxes[i, :2], step[i]) > 0  # i follows j
        blame_i = moving[i] & (~moving[j] | towards)
        blame_j = moving[j] & (~moving[i] | ~towards)
        ego = len(a)
        blame_i |= j == ego  # the ego never yields
        blame_j |= i == ego
        revert = np.unique(np.concatenate([i[blame_i], j[blame_j]]))
        revert = revert[revert < ego]
        revert = revert[trying[revert]]
        if revert.size == 0:
            return new  # remaining overlaps involve only the ego and static objects it never reaches
        trying[revert] = False


def in_lidar_range(ego2global: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) bool: GLOBAL ``boxes`` (N, 7) the LiDAR of the ego at ``ego2global`` can hit (the nearest
    possible surface point within :data:`MAX_RANGE`; +1 m covers the LiDAR's offset from the ego origin)."""
    T, b = ego2global, boxes
    dist = np.hypot(b[:, 0] - T[0, 3], b[:, 1] - T[1, 3]) - 0.5 * np.hypot(b[:, 3], b[:, 4])
    return dist < MAX_RANGE + 1.0


def simulate(layout: SceneLayout) -> list[FrameState]:
    """Step the scene through its keyframes; returns one :class:`FrameState` per keyframe."""
    s = layout.actors.s.copy()
    positions = [s]
    poses = [ego_pose(layout, 0.0)]
    boxes = [actor_boxes(layout, s)]
    for k in range(1, layout.n_frames):
        poses.append(ego_pose(layout, k * DT))
        s = _step(layout, s, boxes[-1], (ego_box(poses[-1]), ego_box(poses[-2])))
        boxes.append(actor_boxes(layout, s))
        positions.append(s)
    positions = np.array(positions)
    steps = np.abs(np.diff(positions, axis=0)) > 1e-6  # (F - 1, N)
    first = steps[:1] if len(steps) else (layout.actors.mobile & (layout.actors.speed != 0))[None]
    moved = np.vstack([first, steps])
    frames = []
    for k, (T, b) in enumerate(zip(poses, boxes)):
        frames.append(FrameState(k, T, b, moved[k], in_lidar_range(T, b), positions[k]))
    return frames

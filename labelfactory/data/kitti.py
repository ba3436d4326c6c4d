"""Adapter for the KITTI object format (``velodyne/``, ``image_2/``, ``calib/``, ``label_2/``).

Frame id = file stem (``000001``); one camera, ``CAM2`` (the left colour camera). KITTI object
frames are independent, so each frame is its own scene, with timestamp 0 and identity poses.

Conversions:

* Camera: ``K = P2[:, :3]``; ``P2``'s fourth column is folded into the extrinsic as
  ``t = inv(K) @ P2[:, 3]``, so ``lidar2cam = [I | t] @ R0_rect @ Tr_velo_to_cam`` and
  ``K @ lidar2cam`` reproduces ``P2 @ R0_rect @ Tr_velo_to_cam`` exactly.
* Labels (``label_2``) live in the rectified camera frame: ``location`` is the bottom-face
  centre, ``dimensions = (h, w, l)``, ``rotation_y`` about camera +y. The centre is
  ``location - (0, h/2, 0)`` (camera y points down), moved to the LiDAR frame with
  ``inv(R0_rect @ Tr_velo_to_cam)``; the yaw is the LiDAR-frame heading of the object's length
  axis ``(cos ry, 0, -sin ry)``, i.e. ``-ry - pi/2`` up to the small camera/LiDAR misalignment.
* GT = labels whose type maps to a detection class (``DontCare``/``Misc``/``Tram`` do not);
  ``num_points`` is counted in the sweep with :func:`count_points_in_boxes`. With the nuScenes
  vocabulary (the default) types map through :data:`KITTI_TYPE_MAP` (Van -> car, Cyclist ->
  bicycle, ...); with any other vocabulary they keep their KITTI names (:data:`KITTI_NATIVE_MAP`,
  Person_sitting -> Pedestrian), each of which must be a class of that vocabulary.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from labelfactory.classes import DEFAULT_VOCABULARY, NUSCENES, CategoryMap, Vocabulary
from labelfactory.data.adapters import AdapterKind, DatasetConfig
from labelfactory.data.checks import check_unique, fingerprint_of, read_image_size, select_cameras
from labelfactory.data.frame import Camera, Frame, GTBoxes, load_points
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.boxes import count_points_in_boxes, normalize_yaw

KITTI_CAMERA = "CAM2"
#: KITTI object label type -> detection class. ``DontCare``, ``Misc`` and ``Tram`` map to None (not GT).
KITTI_TYPE_MAP: dict[str, str | None] = {
    "Car": "car",
    "Van": "car",
    "Truck": "truck",
    "Pedestrian": "pedestrian",
    "Person_sitting": "pedestrian",
    "Cyclist": "bicycle",
    "Tram": None,
    "Misc": None,
    "DontCare": None,
}
KITTI_CATEGORIES = CategoryMap("kitti", KITTI_TYPE_MAP, passthrough=False)
#: KITTI object label type -> class of a KITTI-named vocabulary (``labelfactory.classes.KITTI``).
KITTI_NATIVE_MAP: dict[str, str | None] = {
    **KITTI_TYPE_MAP, "Car": "Car", "Van": "Van", "Truck": "Truck", "Pedestrian": "Pedestrian",
    "Person_sitting": "Pedestrian", "Cyclist": "Cyclist",
}


def kitti_categories(vocabulary: Vocabulary = NUSCENES) -> CategoryMap:
    """How KITTI types become classes of ``vocabulary``; raises :class:`UnknownClassError` when a
    non-nuScenes vocabulary lacks one of the KITTI classes (no box is dropped silently)."""
    if vocabulary.name == DEFAULT_VOCABULARY:
        return KITTI_CATEGORIES
    missing = sorted({c for c in KITTI_NATIVE_MAP.values() if c and c not in vocabulary.index})
    if missing:
        raise UnknownClassError(f"vocabulary {vocabulary.name!r} has no class for KITTI types {missing}",
                                where="classes.vocabulary", fix="add them to the vocabulary (or use vocabulary = \"kitti\")")
    return CategoryMap("kitti", KITTI_NATIVE_MAP, passthrough=False, vocabulary=vocabulary)

#: calibration keys and their value counts; alternatives used by KITTI tracking / raw exports.
_CALIB_KEYS: dict[str, tuple[tuple[str, ...], int]] = {
    "P2": (("P2",), 12),
    "R0_rect": (("R0_rect", "R_rect"), 9),
    "Tr_velo_to_cam": (("Tr_velo_to_cam", "Tr_velo_cam"), 12),
}


@dataclass(frozen=True)
class KittiCalib:
    """Calibration of one frame. ``K`` (3, 3) pixels, ``lidar2cam`` (4, 4) LiDAR -> camera-2 frame
    (OpenCV axes), ``rect2lidar`` (4, 4) rectified camera-0 frame -> LiDAR."""

    K: np.ndarray
    lidar2cam: np.ndarray
    rect2lidar: np.ndarray


@dataclass(frozen=True)
class KittiLabel:
    """One ``label_2`` line: 2D ``bbox`` (left, top, right, bottom) px, ``hwl`` metres,
    ``location`` bottom centre (rectified camera frame, metres), ``rotation_y`` radians."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    hwl: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    line: int


def read_calib(path: str | Path) -> KittiCalib:
    """Parse a KITTI ``calib/*.txt``; raises :class:`DataError` on missing keys, wrong sizes or NaNs."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError("calibration file not found", where=path, fix="copy calib/ together with velodyne/") from None
    values: dict[str, list[str]] = {}
    for line in text.splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            values[key.strip()] = rest.split()
    mats = {}
    for name, (aliases, count) in _CALIB_KEYS.items():
        raw = next((values[a] for a in aliases if a in values), None)
        if raw is None:
            raise DataError(f"calibration has no {name}", where=path, fix="use the KITTI object calib file of this frame")
        try:
            arr = np.array([float(v) for v in raw])
        except ValueError:
            arr = np.zeros(0)
        if arr.size != count or not np.all(np.isfinite(arr)):
            raise DataError(f"{name} must hold {count} finite numbers, got {len(raw)}", where=path,
                            fix="re-copy the calibration file")
        mats[name] = arr.reshape(3, -1)
    K = mats["P2"][:, :3]
    if abs(np.linalg.det(K)) < 1e-9:
        raise DataError("P2[:, :3] is singular", where=path, fix="re-copy the calibration file")
    rect = np.eye(4)
    rect[:3, :3] = mats["R0_rect"]
    velo2cam = np.eye(4)
    velo2cam[:3, :] = mats["Tr_velo_to_cam"]
    velo2rect = rect @ velo2cam
    if abs(np.linalg.det(velo2rect)) < 1e-9:
        raise DataError("R0_rect @ Tr_velo_to_cam is singular", where=path, fix="re-copy the calibration file")
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.solve(K, mats["P2"][:, 3])
    return KittiCalib(K=K, lidar2cam=offset @ velo2rect, rect2lidar=np.linalg.inv(velo2rect))


def read_labels(path: str | Path) -> list[KittiLabel]:
    """Parse a KITTI ``label_2/*.txt`` (15 fields per line, an optional 16th score is ignored)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError("label file not found", where=path,
                        fix="copy label_2/ completely (or remove the folder for unlabelled data)") from None
    labels = []
    for i, line in enumerate(lines, start=1):
        f = line.split()
        if not f:
            continue
        try:
            if len(f) < 15:
                raise ValueError(f"{len(f)} fields, expected 15")
            num = [float(v) for v in f[1:15]]
        except ValueError as exc:
            raise DataError(f"line {i}: {exc}", where=path,
                            fix="fix the line (type truncated occluded alpha 4x bbox h w l x y z rotation_y)") from None
        labels.append(KittiLabel(f[0], num[0], int(num[1]), num[2], tuple(num[3:7]), tuple(num[7:10]),
                                 tuple(num[10:13]), num[13], i))
    return labels


def labels_to_boxes(labels: list[KittiLabel], calib: KittiCalib) -> np.ndarray:
    """LiDAR-frame boxes (N, 7) of KITTI labels, in the box convention (centre z)."""
    if not labels:
        return np.zeros((0, 7))
    hwl = np.array([lb.hwl for lb in labels], dtype=np.float64)
    loc = np.array([lb.location for lb in labels], dtype=np.float64)
    ry = np.array([lb.rotation_y for lb in labels], dtype=np.float64)
    centre_rect = loc - np.stack([np.zeros_like(ry), hwl[:, 0] / 2, np.zeros_like(ry)], axis=1)
    R, t = calib.rect2lidar[:3, :3], calib.rect2lidar[:3, 3]
    heading = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=1) @ R.T
    boxes = np.empty((len(labels), 7))
    boxes[:, :3] = centre_rect @ R.T + t
    boxes[:, 3:6] = hwl[:, [2, 1, 0]]
    boxes[:, 6] = normalize_yaw(np.arctan2(heading[:, 1], heading[:, 0]))
    return boxes


class KittiAdapter:
    """Frames of a KITTI object split (``root`` holds ``velodyne/`` or ``training/velodyne/``)."""

    name = "kitti"

    def __init__(self, root: str | Path, cameras: list[str] | tuple[str, ...] = (), max_frames: int = 0,
                 vocabulary: Vocabulary = NUSCENES):
        self._args = (root, list(cameras), max_frames, vocabulary)
        self.categories = kitti_categories(vocabulary)
        root = Path(root).absolute()
        self.root = next((r for r in (root, root / "training") if (r / "velodyne").is_dir()), None)
        if self.root is None:
            raise DataError("no velodyne/ folder", where=root,
                            fix="set dataset.root to the KITTI split folder holding velodyne/, image_2/, calib/, label_2/")
        self.cameras = select_cameras([KITTI_CAMERA], list(cameras), self.root)
        self.has_labels = (self.root / "label_2").is_dir()
        frames = check_unique(sorted(p.stem for p in (self.root / "velodyne").glob("*.bin")), self.root / "velodyne")
        self._frames = frames[:max_frames] if max_frames else frames
        self._known = set(frames)

    def __reduce__(self):
        return (type(self), self._args)

    def for_vocabulary(self, vocabulary: Vocabulary) -> "KittiAdapter":
        """This adapter with its types mapped into ``vocabulary`` (:func:`kitti_categories`)."""
        return type(self)(*self._args[:3], vocabulary)

    def _paths(self, frame_id: str) -> dict[str, Path]:
        if frame_id not in self._known:
            raise DataError(f"unknown frame id {frame_id!r}", where=self.root, fix="use an id from list_frames()")
        return {
            "velodyne": self.root / "velodyne" / f"{frame_id}.bin",
            "image": self.root / "image_2" / f"{frame_id}.png",
            "calib": self.root / "calib" / f"{frame_id}.txt",
            "label": self.root / "label_2" / f"{frame_id}.txt",
        }

    # ---------------------------------------------------------------- protocol
    def list_frames(self) -> list[str]:
        return list(self._frames)

    def fingerprint(self, frame_id: str) -> str:
        p = self._paths(frame_id)
        texts = {}
        for key in ("calib", "label"):
            try:
                texts[key] = hashlib.sha256(p[key].read_bytes()).hexdigest()
            except OSError:
                texts[key] = None
        record = {"texts": texts, "cameras": self.cameras}
        if self.categories is not KITTI_CATEGORIES:  # the class names GT gets are part of what load returns
            record["vocabulary"] = self.categories.vocabulary.to_table()
        return fingerprint_of(self.name, record, [p["velodyne"], p["image"]])

    def load(self, frame_id: str) -> Frame:
        p = self._paths(frame_id)
        calib = read_calib(p["calib"])
        width, height = read_image_size(p["image"])
        points = load_points(p["velodyne"], "kitti_bin")
        gt = self._gt(frame_id, p["label"], calib, points) if self.has_labels else GTBoxes.empty()
        camera = Camera(KITTI_CAMERA, str(p["image"]), calib.K, calib.lidar2cam, width, height)
        return Frame(
            frame_id=frame_id,
            scene_id=frame_id,
            timestamp=0,
            lidar_path=str(p["velodyne"]),
            lidar_format="kitti_bin",
            cameras=(camera,),
            gt=gt,
            dataset=self.name,
        )

    def annotations_2d(self, frame_id: str) -> list[dict]:
        """The human-annotated ``label_2`` 2D boxes of labels with a detection class."""
        p = self._paths(frame_id)
        if not self.has_labels:
            return []
        out = []
        for lb, cls in self._gt_labels(p["label"]):
            x1, y1, x2, y2 = lb.bbox
            out.append({"camera": KITTI_CAMERA, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "class_name": cls})
        return out

    # ----------------------------------------------------------------- helpers
    def _gt_labels(self, path: Path) -> list[tuple[KittiLabel, str]]:
        out = []
        for lb in read_labels(path):
            try:
                cls = self.categories.to_class(lb.type)
            except UnknownClassError as exc:
                raise UnknownClassError(exc.message, where=f"{path}:{lb.line}", fix=exc.fix) from None
            if cls is not None:
                out.append((lb, cls))
        return out

    def _gt(self, frame_id: str, path: Path, calib: KittiCalib, points: np.ndarray) -> GTBoxes:
        kept = self._gt_labels(path)
        if not kept:
            return GTBoxes.empty()
        labels = [lb for lb, _ in kept]
        hwl = np.array([lb.hwl for lb in labels])
        bad = [lb.line for lb, ok in zip(labels, np.all(np.isfinite(hwl) & (hwl > 0), axis=1)) if not ok]
        if bad:
            raise DataError(f"lines {bad[:5]} have non-positive or non-finite dimensions", where=path,
                            fix="fix or remove these labels")
        boxes = labels_to_boxes(labels, calib)
        return GTBoxes(
            boxes=boxes,
            classes=np.array([cls for _, cls in kept], dtype=object),
            num_points=count_points_in_boxes(points, boxes),
            ids=np.array([f"{frame_id}:{lb.line - 1}" for lb in labels], dtype=object),
        )


class KittiConfig(DatasetConfig):
    """``root``: the folder holding ``training/`` or ``velodyne/``."""

    kind: Literal["kitti"] = "kitti"


ADAPTER = AdapterKind("kitti", KittiConfig, lambda c: KittiAdapter(c.root, c.cameras, c.max_frames), KITTI_CATEGORIES)

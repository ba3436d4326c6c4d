"""Model inputs: :class:`~labelfactory.data.frame.Frame` objects + boxes -> per-frame samples -> a batch.

* Images are read as RGB, resized to the model's input size and normalised with ImageNet statistics;
  intrinsics are rescaled to the resized image under the OpenCV pixel-centre convention
  (``u' + 0.5 = s (u + 0.5)``).
* Points become ``(x, y, z, intensity)`` float32 with intensity in [0, 1], cropped to the model grid's
  x/y/z range, and subsampled to ``max_points`` with a generator seeded by the frame id (reproducible).
  With ``InputSpec.time_lag`` a fifth column holds each point's time lag, seconds before the keyframe
  (:meth:`Frame.points_and_lag`: 0 for the keyframe's points; past sweeps show a mover's smear).
* Boxes are ``(N, 7)`` in the box convention with class names of the model's vocabulary
  (``InputSpec.vocabulary``, encoded in its order); bad values raise :class:`~labelfactory.errors.DataError`
  naming the frame.

A :class:`Batch` pads cameras to the largest count of the batch (``camera_valid`` marks real ones)
and concatenates points with a ``point_batch`` frame index; boxes stay per-frame lists.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np
import torch

from labelfactory.boxes import Boxes
from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.data.frame import Camera, Frame
from labelfactory.data.lidar import lidar_format as get_lidar_format
from labelfactory.errors import DataError
from labelfactory.imageio import read_image
from labelfactory.models.config import StudentConfig, TeacherConfig
from labelfactory.models.grid import BEVGrid
from labelfactory.models.hpd import HeatmapProposals

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class InputSpec:
    """What a model reads from a frame. ``image_size`` (W, H) or None for no images; ``cameras``
    restricts to named cameras (None = all, in frame order); ``vocabulary``: the classes target
    names are encoded into (the model's); ``time_lag``: points carry the time-lag column."""

    grid: BEVGrid
    image_size: tuple[int, int] | None = None
    load_points: bool = False
    max_points: int = 60_000
    cameras: tuple[str, ...] | None = None
    vocabulary: Vocabulary = NUSCENES
    time_lag: bool = False

    @classmethod
    def for_teacher(cls, cfg: TeacherConfig, cameras: tuple[str, ...] | None = None) -> "InputSpec":
        return cls(cfg.grid, (cfg.image_width, cfg.image_height), cfg.needs_points, cfg.max_points, cameras, cfg.vocabulary)

    @classmethod
    def for_student(cls, cfg: StudentConfig) -> "InputSpec":
        return cls(cfg.grid, None, True, cfg.max_points, vocabulary=cfg.vocabulary, time_lag=cfg.time_lag)


class LocalQueries(Boxes):
    """Teacher local-stream inputs of one frame (a :class:`~labelfactory.boxes.Boxes`): GBS ``boxes``
    (M, 7) with class indices ``labels`` (M,), and for training the matched seen GT: ``target_boxes``
    (M, 7), ``target_labels`` (M,) (-1 where unmatched) and ``matched`` (M,) bool."""

    __slots__ = ()

    def __init__(self, boxes: np.ndarray, labels: np.ndarray, target_boxes: np.ndarray, target_labels: np.ndarray,
                 matched: np.ndarray):
        super().__init__(boxes, labels=labels, target_boxes=target_boxes, target_labels=target_labels, matched=matched)


@dataclass
class FrameSample:
    """One frame's model inputs (numpy). Images (N, 3, H, W) float32 normalised, ``intrinsics`` (N, 3, 3)
    of the resized images, ``lidar2cam`` (N, 4, 4); ``points`` (P, 4), (P, 5) with the time lag; target ``boxes`` (G, 7),
    ``labels`` (G,), ``velocity`` (G, 2) m/s (NaN unknown)."""

    frame_id: str
    images: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    lidar2cam: np.ndarray | None = None
    points: np.ndarray | None = None
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    local: LocalQueries | None = None
    teacher_proposals: HeatmapProposals | None = None


@dataclass
class Batch:
    """A collated batch of ``B`` frames (see module docstring for layouts)."""

    frame_ids: list[str]
    images: torch.Tensor | None  # (B, N, 3, H, W)
    intrinsics: torch.Tensor | None  # (B, N, 3, 3)
    lidar2cam: torch.Tensor | None  # (B, N, 4, 4)
    camera_valid: torch.Tensor | None  # (B, N) bool
    points: torch.Tensor | None  # (P, 4), (P, 5) with the time lag (s)
    point_batch: torch.Tensor | None  # (P,) int64
    boxes: list[np.ndarray]
    labels: list[np.ndarray]
    velocity: list[np.ndarray]
    local: list[LocalQueries | None]
    teacher_proposals: list[HeatmapProposals] | None

    def __len__(self) -> int:
        return len(self.frame_ids)

    def to(self, device: torch.device | str) -> "Batch":
        """This batch with its tensors (images, cameras, points, teacher proposals) on ``device``, in
        one copy each; the per-frame numpy targets and local queries stay on the host (the models
        move what they read of them); a tensor already there is not copied."""
        device = torch.device(device)

        def move(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device, non_blocking=True)

        proposals = None if self.teacher_proposals is None else [
            HeatmapProposals(*(move(v) for v in (p.centers, p.probs, p.labels, p.scores))) for p in self.teacher_proposals]
        return replace(self, images=move(self.images), intrinsics=move(self.intrinsics), lidar2cam=move(self.lidar2cam),
                       camera_valid=move(self.camera_valid), points=move(self.points), point_batch=move(self.point_batch),
                       teacher_proposals=proposals)

    @property
    def image_size(self) -> tuple[int, int]:
        """(W, H) of the model's input images."""
        if self.images is None:
            raise ValueError("batch has no images")
        return int(self.images.shape[-1]), int(self.images.shape[-2])


# --------------------------------------------------------------------------- validation


def encode_labels(class_names: Sequence[str], where: str, vocabulary: Vocabulary = NUSCENES) -> np.ndarray:
    """Class names -> indices into ``vocabulary``'s classes, (N,) int64; unknown names raise."""
    return np.asarray([vocabulary.index[vocabulary.check(str(n), where=where)] for n in class_names], dtype=np.int64)


def check_boxes(boxes: np.ndarray, where: str, what: str = "boxes", allow_nan_rows: bool = False) -> np.ndarray:
    """Return ``boxes`` as float64 (N, 7); raise :class:`DataError` for bad shapes, non-finite values or
    non-positive sizes (rows that are entirely NaN are allowed when ``allow_nan_rows``)."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim == 1 and b.size == 0:
        b = b.reshape(0, 7)
    if b.ndim != 2 or b.shape[1] != 7:
        raise DataError(f"{what} must have shape (N, 7) [x, y, z, l, w, h, yaw], got {b.shape}", where=where,
                        fix="pass boxes in the labelfactory box convention")
    rows = ~np.all(np.isnan(b), axis=1) if allow_nan_rows else np.ones(b.shape[0], bool)
    bad = rows & ~(np.all(np.isfinite(b), axis=1) & np.all(b[:, 3:6] > 0, axis=1))
    if bad.any():
        raise DataError(f"{int(bad.sum())} of {b.shape[0]} {what} are non-finite or have non-positive size "
                        f"(first: {b[np.flatnonzero(bad)[0]].tolist()})", where=where,
                        fix="drop or repair these boxes upstream")
    return b


def make_local_queries(
    boxes: np.ndarray,
    class_names: Sequence[str],
    target_boxes: np.ndarray | None = None,
    target_class_names: Sequence[str | None] | None = None,
    where: str = "local queries",
    vocabulary: Vocabulary = NUSCENES,
) -> LocalQueries:
    """Local-stream inputs. ``target_boxes`` (M, 7) holds each proposal's matched seen GT box, a NaN
    row where unmatched; ``target_class_names`` its class (None/"" where unmatched). Without targets
    (inference) every proposal is unmatched. In training, unmatched seen-class proposals are taught
    "background" and unmatched unseen-class proposals are ignored by the loss. Class names are
    encoded into ``vocabulary`` (the model's)."""
    b = check_boxes(boxes, where, "local boxes")
    labels = encode_labels(class_names, where, vocabulary)
    if labels.shape[0] != b.shape[0]:
        raise DataError(f"{b.shape[0]} local boxes but {labels.shape[0]} class names", where=where, fix="pass one class per box")
    m = b.shape[0]
    if target_boxes is None:
        return LocalQueries(b, labels, np.full((m, 7), np.nan), np.full(m, -1, np.int64), np.zeros(m, bool))
    t = check_boxes(target_boxes, where, "local target boxes", allow_nan_rows=True)
    if t.shape[0] != m or target_class_names is None or len(target_class_names) != m:
        raise DataError(f"need one target box and class per local box ({m}), got {t.shape[0]} boxes", where=where,
                        fix="pass NaN rows / None classes for unmatched proposals")
    matched = ~np.all(np.isnan(t), axis=1)
    names = [n if ok else None for n, ok in zip(target_class_names, matched)]
    if any(ok and not n for n, ok in zip(names, matched)):
        raise DataError("a matched local target has no class name", where=where, fix="give every matched target its GT class")
    t_labels = np.full(m, -1, np.int64)
    if matched.any():
        t_labels[matched] = encode_labels([n for n in names if n], where, vocabulary)
    return LocalQueries(b, labels, t, t_labels, matched)


# --------------------------------------------------------------------------- sensors


def load_camera_image(camera: Camera) -> np.ndarray:
    """RGB uint8 (H, W, 3) image of ``camera``; raises :class:`DataError` when missing, unreadable or
    not of the calibrated size."""
    img = read_image(camera.image_path, cv2.IMREAD_COLOR)
    if img is None:
        raise DataError("image missing or unreadable", where=camera.image_path, fix="check the dataset root and the image file")
    check_image_size(img, camera)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def check_image_size(image: np.ndarray, camera: Camera) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[:2] != (camera.height, camera.width):
        raise DataError(f"image is {image.shape}, calibration expects {camera.height}x{camera.width}x3",
                        where=camera.image_path, fix="use the images the calibration belongs to")


def scale_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized from ``src_size`` to ``dst_size`` (both (W, H)), pixel-centre exact."""
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def prepare_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> normalised float32 (3, size[1], size[0])."""
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    chw = (resized.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(chw.transpose(2, 0, 1))


def prepare_points(points: np.ndarray, lidar_format: str, grid: BEVGrid, max_points: int, seed_key: str,
                   lag: np.ndarray | None = None) -> np.ndarray:
    """Raw LiDAR points (P, >=4) -> (P', 4) float32 ``(x, y, z, intensity in [0, 1])`` inside the grid,
    at most ``max_points`` (uniform subsample seeded by ``seed_key``); with ``lag`` (P,) seconds,
    (P', 5) with the lag of each kept point last."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] < 4:
        raise DataError(f"points must be (P, >=4), got {pts.shape}", where=seed_key, fix="load points with Frame.points()")
    if lag is not None and np.shape(lag) != (pts.shape[0],):
        raise DataError(f"{np.shape(lag)} time lags for {pts.shape[0]} points", where=seed_key,
                        fix="pass the lags of Frame.points_and_lag() with its points")
    scale = get_lidar_format(lidar_format, where=seed_key).intensity_scale
    out = pts[:, :4].copy()
    out[:, 3] = np.clip(out[:, 3] * scale, 0.0, 1.0)
    if lag is not None:
        out = np.c_[out, np.asarray(lag, dtype=np.float32)]
    x, y, z = out[:, 0], out[:, 1], out[:, 2]
    keep = (x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max) & (z >= grid.z_min) & (z < grid.z_max)
    out = out[keep]
    if out.shape[0] > max_points:
        rng = np.random.default_rng(zlib.crc32(seed_key.encode()))
        out = out[np.sort(rng.choice(out.shape[0], max_points, replace=False))]
    return out


# --------------------------------------------------------------------------- samples and batches


def make_sample(
    frame: Frame,
    spec: InputSpec,
    boxes: np.ndarray | None = None,
    class_names: Sequence[str] | None = None,
    *,
    velocity: np.ndarray | None = None,
    local: LocalQueries | None = None,
    images: Sequence[np.ndarray] | None = None,
    points: np.ndarray | None = None,
    lag: np.ndarray | None = None,
    teacher_proposals: HeatmapProposals | None = None,
) -> FrameSample:
    """Build one frame's inputs.

    ``boxes`` (G, 7) and ``class_names`` (G,) are the training targets (the label pool); ``velocity``
    (G, 2) m/s or NaN. ``images`` (RGB uint8 arrays in the order of the selected cameras) and ``points``
    (raw (P, >=4) as :meth:`Frame.points` returns) override reading the files; with ``spec.time_lag``,
    ``lag`` (P,) seconds goes with them (:meth:`Frame.points_and_lag` when read from the files).
    """
    where = f"frame {frame.frame_id}"
    b = check_boxes(np.zeros((0, 7)) if boxes is None else boxes, where)
    names = [] if class_names is None else list(class_names)
    if len(names) != b.shape[0]:
        raise DataError(f"{b.shape[0]} boxes but {len(names)} class names", where=where, fix="pass one class name per box")
    vel = np.full((b.shape[0], 2), np.nan) if velocity is None else np.asarray(velocity, np.float64).reshape(-1, 2)
    if vel.shape[0] != b.shape[0]:
        raise DataError(f"{vel.shape[0]} velocities for {b.shape[0]} boxes", where=where, fix="pass one (vx, vy) per box")
    sample = FrameSample(frame.frame_id, boxes=b, labels=encode_labels(names, where, spec.vocabulary), velocity=vel, local=local,
                         teacher_proposals=teacher_proposals)
    if spec.image_size is not None:
        cams = list(frame.cameras) if spec.cameras is None else [frame.camera(n) for n in spec.cameras]
        if not cams:
            raise DataError("frame has no cameras but the model needs images", where=where, fix="use a dataset with cameras")
        if images is not None and len(images) != len(cams):
            raise DataError(f"{len(images)} images for {len(cams)} cameras", where=where, fix="pass one image per camera")
        imgs = []
        for i, cam in enumerate(cams):
            img = load_camera_image(cam) if images is None else np.asarray(images[i])
            if images is not None:
                check_image_size(img, cam)
            imgs.append(prepare_image(img, spec.image_size))
        sample.images = np.stack(imgs)
        sample.intrinsics = np.stack([scale_intrinsics(c.K, (c.width, c.height), spec.image_size) for c in cams])
        sample.lidar2cam = np.stack([c.lidar2cam for c in cams])
    if spec.load_points:
        if not spec.time_lag:
            raw, lag = (frame.points() if points is None else points), None
        elif points is None:
            raw, lag = frame.points_and_lag()
        elif lag is None:
            raise DataError("the model reads each point's time lag but points came without one", where=where,
                            fix="pass lag= with points (Frame.points_and_lag())")
        else:
            raw = points
        sample.points = prepare_points(raw, frame.lidar_format, spec.grid, spec.max_points, frame.frame_id, lag)
    return sample


def collate(samples: Sequence[FrameSample]) -> Batch:
    """Stack samples into a :class:`Batch` (cameras padded, points concatenated)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    images = intrinsics = lidar2cam = camera_valid = None
    with_images = [s.images is not None for s in samples]
    if any(with_images):
        if not all(with_images):
            raise ValueError("either every sample of a batch has images or none has")
        n = max(s.images.shape[0] for s in samples)
        _, c, h, w = samples[0].images.shape
        B = len(samples)
        images = torch.zeros(B, n, c, h, w)
        intrinsics = torch.eye(3).repeat(B, n, 1, 1)
        lidar2cam = torch.eye(4).repeat(B, n, 1, 1)
        camera_valid = torch.zeros(B, n, dtype=torch.bool)
        for i, s in enumerate(samples):
            k = s.images.shape[0]
            if s.images.shape[1:] != (c, h, w):
                raise ValueError(f"sample {s.frame_id} has images {s.images.shape[1:]}, expected {(c, h, w)}")
            images[i, :k] = torch.from_numpy(s.images)
            intrinsics[i, :k] = torch.from_numpy(s.intrinsics.astype(np.float32))
            lidar2cam[i, :k] = torch.from_numpy(s.lidar2cam.astype(np.float32))
            camera_valid[i, :k] = True
    points = point_batch = None
    if any(s.points is not None for s in samples):
        width = {s.points.shape[1] for s in samples if s.points is not None}
        if len(width) > 1:
            raise ValueError(f"samples of one batch have points of {sorted(width)} columns (with and without time lag)")
        pts = [np.zeros((0, *width), np.float32) if s.points is None else s.points for s in samples]
        points = torch.from_numpy(np.concatenate(pts).astype(np.float32))
        point_batch = torch.cat([torch.full((p.shape[0],), i, dtype=torch.int64) for i, p in enumerate(pts)])
    proposals = None
    if any(s.teacher_proposals is not None for s in samples):
        width = next(s.teacher_proposals.probs.shape[1] for s in samples if s.teacher_proposals is not None)
        proposals = [s.teacher_proposals or HeatmapProposals.from_numpy(np.zeros((0, 2)), np.zeros((0, width)),
                                                                        np.zeros(0), np.zeros(0)) for s in samples]
    return Batch(
        frame_ids=[s.frame_id for s in samples],
        images=images, intrinsics=intrinsics, lidar2cam=lidar2cam, camera_valid=camera_valid,
        points=points, point_batch=point_batch,
        boxes=[s.boxes for s in samples], labels=[s.labels for s in samples], velocity=[s.velocity for s in samples],
        local=[s.local for s in samples], teacher_proposals=proposals,
    )

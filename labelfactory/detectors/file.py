"""Import 2D detections made elsewhere.

Formats (``detect2d.file.format``):

* ``coco``: a COCO detection-results JSON. Either the dataset-style object
  ``{"images": [{id, file_name}], "categories": [{id, name}], "annotations": [{image_id,
  category_id, bbox: [x, y, w, h], score}]}`` or a bare results list whose entries name their
  image (``file_name``, or a string ``image_id``) and class (``category_name``). Images are tied
  to frames by ``image_map``: a JSON object ``{image file name: {"frame_id": ..., "camera": ...}}``
  (keys match exactly or by base name).
* ``parquet``: a file or directory of Parquet shards in the ``detections_2d`` schema (the output
  of this stage, e.g. from another machine). The original ``detector`` columns are kept when
  the source holds a single detector.
* ``sam3``: the per-camera SAM3 metadata layout. ``path`` is either one frame's folder
  (``metadata/CAM_*.json``; then ``image_map`` maps ``CAM_*.json`` to frame and camera) or a root
  of per-frame folders ``<frame_id>/metadata/CAM_*.json`` (camera = file stem). Each file holds
  ``{"instances": [{class_name, score, bbox: [x1, y1, x2, y2]}, ...]}``; ``class_mapping.json``
  next to ``metadata/`` (or at the root) maps prompts to classes (``sam3_prompt_to_nuscenes``).

Category / prompt names become detection classes through ``class_map`` (an explicit ``""``
ignores a category, e.g. COCO's "traffic light"), then the vocabulary itself (``"traffic cone"``
and ``"traffic_cone"`` both work); anything else raises :class:`UnknownClassError` naming the file.
Images the map does not know are *unmatched*: logged as a warning and counted in the shard
metadata. A frame (or a camera of it) that the file does not cover at all raises
:class:`DataError` (formats with an image list only: ``coco``, ``sam3``), so a partial export
never silently reads as "nothing detected". For every format, a file whose frames cover less
than ``min_frame_fraction`` of the run's frames (as ingest recorded them in the run store; none
at all, e.g. another dataset's export) raises a :class:`DataError` naming what it did match, and
detections whose camera names differ from the frame's only in case (``cam_front``) are an error,
not zero detections.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labelfactory.classes import DEFAULT_VOCABULARY, NUSCENES, Vocabulary
from labelfactory.data.frame import Frame
from labelfactory.detectors.base import Detections2D, file_digest
from labelfactory.detectors.formats import ClassResolver, ImageMap, read_coco, read_parquet, read_sam3
from labelfactory.detectors.registry import Backend
from labelfactory.errors import ConfigError, DataError, UnknownClassError

log = logging.getLogger(__name__)

#: default of ``detect2d.file.min_frame_fraction``.
MIN_FRAME_FRACTION = 0.5

class FileConfig(BaseModel):
    """Where the imported detections are and how to read them."""

    model_config = ConfigDict(extra="forbid")

    #: the detections file or folder (see the module docstring for each format's layout).
    path: str | None = None
    #: "coco" (results JSON + image_map), "parquet" (detections_2d shards) or "sam3" (metadata/CAM_*.json).
    format: Literal["coco", "parquet", "sam3"] = "parquet"
    #: JSON ``{image file name: {"frame_id": ..., "camera": ...}}`` (coco; single-frame sam3).
    image_map: str | None = None
    #: source category / prompt name -> detection class ("" = ignore that category).
    class_map: dict[str, str] = {}
    #: the file must hold detections (or, coco/sam3, an image) of at least this fraction of the
    #: run's frames (the default is left out of the dumped config, so cache keys stay as they were).
    min_frame_fraction: float = Field(MIN_FRAME_FRACTION, ge=0.0, le=1.0,
                                      exclude_if=lambda v: v == MIN_FRAME_FRACTION)


@dataclass(frozen=True)
class DetectionIndex:
    """Imported detections grouped by ``(frame_id, camera)``.

    ``covered``: frame -> cameras the file holds an image for (empty ones included), or None
    when the format cannot tell (parquet). ``unmatched``: image keys of the file that map to no
    frame. ``simulated``: the source holds simulated detections (a re-imported simulated run).
    ``version``: the source detector's version (parquet) or ``digest``, the first 12 hex of the
    sha256 of the source files.
    """

    source: str
    format: str
    detector: str
    version: str
    digest: str
    groups: dict[str, dict[str, Detections2D]]
    covered: dict[str, frozenset[str]] | None
    unmatched: tuple[str, ...]
    simulated: bool = False

    @property
    def num_detections(self) -> int:
        return sum(len(d) for cams in self.groups.values() for d in cams.values())


def load_index(cfg: FileConfig, vocabulary: Vocabulary | None = NUSCENES) -> DetectionIndex:
    """Read and validate the detections file once (cached per file state within a process); class
    names resolve into ``vocabulary`` (the run's; None: left unchecked, for the file's metadata)."""
    if not cfg.path:
        raise ConfigError("the file backend needs a detections file", where="detect2d.file.path",
                          fix="set detect2d.file.path (and detect2d.file.format)")
    path = Path(cfg.path)
    stamp = _stamp(path) + (_stamp(Path(cfg.image_map)) if cfg.image_map else ())
    vocab_json = ("*" if vocabulary is None else "" if vocabulary.name == DEFAULT_VOCABULARY
                  else json.dumps(vocabulary.to_table(), sort_keys=True))
    return _load_index_cached(cfg.model_dump_json(), stamp, vocab_json)


def _stamp(path: Path) -> tuple:
    try:
        if path.is_dir():
            files = sorted(p for p in path.rglob("*") if p.is_file())
            return tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files)
        st = path.stat()
        return ((str(path), st.st_size, st.st_mtime_ns),)
    except OSError:
        return ((str(path), None),)


@dataclass
class _Parsed:
    """What one format reader hands to :class:`DetectionIndex`."""

    groups: dict[str, dict[str, Detections2D]]
    covered: dict[str, set[str]] | None
    unmatched: list[str]
    files: list[Path]
    detector: str
    version: str | None = None
    simulated: bool = False


def _index_coco(cfg: FileConfig, path: Path, image_map: ImageMap | None, vocabulary: Vocabulary | None) -> _Parsed:
    if image_map is None:
        raise ConfigError("COCO results need an image map to find each image's frame and camera",
                          where="detect2d.file.image_map",
                          fix='write {"<image file name>": {"frame_id": ..., "camera": ...}} and set its path')
    rows, listed = read_coco(path, ClassResolver(cfg.class_map, str(path), vocabulary))
    targets = {img: image_map.lookup(img) for img in listed}
    covered: dict[str, set[str]] = {}
    for t in targets.values():
        if t is not None:
            covered.setdefault(t[0], set()).add(t[1])
    keep = [i for i, k in enumerate(rows.keys) if targets[k] is not None]
    groups = rows.subset(keep, [targets[rows.keys[i]] for i in keep]).grouped()
    unmatched = sorted(img for img, t in targets.items() if t is None)
    return _Parsed(groups, covered, unmatched, [path], "file:coco")


def _index_sam3(cfg: FileConfig, path: Path, image_map: ImageMap | None, vocabulary: Vocabulary | None) -> _Parsed:
    rows, listed, unmatched, files = read_sam3(path, image_map, cfg.class_map, vocabulary)
    covered: dict[str, set[str]] = {}
    for frame_id, cam in listed:
        covered.setdefault(frame_id, set()).add(cam)
    return _Parsed(rows.grouped(), covered, unmatched, files, "file:sam3")


def _index_parquet(cfg: FileConfig, path: Path, image_map: ImageMap | None, vocabulary: Vocabulary | None) -> _Parsed:
    groups, source, simulated = read_parquet(path, ClassResolver(cfg.class_map, str(path), vocabulary))
    files = sorted(path.rglob("*.parquet")) if path.is_dir() else [path]
    detector, version = source if source is not None else ("file:parquet", None)
    return _Parsed(groups, None, [], files, detector, version, simulated)


_READERS = {"coco": _index_coco, "sam3": _index_sam3, "parquet": _index_parquet}


@lru_cache(maxsize=8)
def _load_index_cached(cfg_json: str, stamp: tuple, vocab_json: str = "") -> DetectionIndex:
    cfg = FileConfig.model_validate_json(cfg_json)
    vocabulary = None if vocab_json == "*" else Vocabulary.from_table(json.loads(vocab_json)) if vocab_json else NUSCENES
    path = Path(cfg.path)
    image_map = ImageMap(cfg.image_map) if cfg.image_map else None
    parsed = _READERS[cfg.format](cfg, path, image_map, vocabulary)
    digest = file_digest(parsed.files)
    if parsed.unmatched:
        log.warning("%s: %d images match no frame/camera in the image map and are ignored: %s%s", path,
                    len(parsed.unmatched), ", ".join(parsed.unmatched[:5]), " ..." if len(parsed.unmatched) > 5 else "")
    return DetectionIndex(
        source=str(path), format=cfg.format, detector=parsed.detector, version=parsed.version or digest,
        digest=digest, groups=parsed.groups,
        covered=None if parsed.covered is None else {f: frozenset(c) for f, c in parsed.covered.items()},
        unmatched=tuple(parsed.unmatched), simulated=parsed.simulated,
    )


class FileDetector:
    """:class:`~labelfactory.detectors.base.Detector2D` over a :class:`DetectionIndex`."""

    apply_nms = True

    def __init__(self, index: DetectionIndex, classes: tuple[str, ...]):
        self.index = index
        self.classes = tuple(classes)
        self.name, self.version = index.detector, index.version

    def detect(self, frame: Frame) -> Detections2D:
        idx, where = self.index, self.index.source
        if idx.covered is not None:
            have = idx.covered.get(frame.frame_id, frozenset())
            missing = [c.name for c in frame.cameras if c.name not in have]
            if missing:
                raise DataError(f"frame {frame.frame_id}: cameras {missing} have no image in the detections file "
                                f"(it covers {sorted(have) or 'none of this frame'})", where=where,
                                fix="run the detector on those images and add them (or fix the image map)")
        frame_groups = idx.groups.get(frame.frame_id, {})
        parts = []
        for cam in frame.cameras:
            dets = frame_groups.get(cam.name)
            if dets is None:
                continue
            outside = ((dets.boxes[:, 0] >= cam.width) | (dets.boxes[:, 1] >= cam.height)
                       | (dets.boxes[:, 2] <= 0) | (dets.boxes[:, 3] <= 0))
            if outside.any():
                raise DataError(f"frame {frame.frame_id} {cam.name}: {int(outside.sum())} boxes lie entirely outside "
                                f"the {cam.width}x{cam.height} image (first {dets.boxes[outside][0].tolist()})",
                                where=where, fix="check the image map (wrong camera?) and the box pixel units")
            parts.append(dets)
        other = sorted(set(frame_groups) - {c.name for c in frame.cameras})
        by_case = {c.name.lower(): c.name for c in frame.cameras}
        renamed = [(o, by_case[o.lower()]) for o in other if o.lower() in by_case]
        if renamed:
            raise DataError(f"frame {frame.frame_id}: detections of cameras {[o for o, _ in renamed]} differ from the "
                            f"frame's {[c for _, c in renamed]} only in case", where=where,
                            fix="write the camera names exactly as the dataset does (e.g. in the image map / "
                                "camera column)")
        if other:
            log.warning("%s: frame %s: detections of cameras %s not in the frame (dataset.cameras?) are ignored",
                        where, frame.frame_id, other)
        return Detections2D.concat(parts)


def metadata(cfg: FileConfig) -> dict[str, str]:
    try:
        index = load_index(cfg)
    except UnknownClassError:  # a class_map into another vocabulary: the metadata does not need the classes
        index = load_index(cfg, None)
    return {
        "detector": index.detector,
        "simulated": "true" if index.simulated else "false",
        "detections_file": index.source,
        "detections_format": index.format,
        "detections_version": index.version,
        "detections_sha256": index.digest,
        "detections_total": str(index.num_detections),
        "unmatched_images": str(len(index.unmatched)),
    }


def check_run_coverage(index: DetectionIndex, run_frames: list[str], min_fraction: float) -> None:
    """Raise :class:`DataError` when the file's frames cover none, or less than ``min_fraction``,
    of ``run_frames``; the message names what matched and what the file holds."""
    in_file = set(index.groups) | set(index.covered or {})
    matched = [f for f in run_frames if f in in_file]
    if run_frames and (not matched or len(matched) < min_fraction * len(run_frames)):
        cameras = sorted({c for cams in index.groups.values() for c in cams} | {c for cams in (index.covered or {}).values()
                                                                                for c in cams})
        raise DataError(
            f"the detections file matches {len(matched)} of the run's {len(run_frames)} frames "
            f"({'none' if not matched else ', '.join(matched[:3]) + (' ...' if len(matched) > 3 else '')}); "
            f"it holds {len(in_file)} frames (e.g. {sorted(in_file)[:3]}) and cameras {cameras[:8]}, the run's frames "
            f"are e.g. {run_frames[:3]}", where=index.source,
            fix="import the detections of this dataset (frame ids as ingest lists them), or lower "
                f"detect2d.file.min_frame_fraction (now {min_fraction})")


def _run_frames(config) -> list[str] | None:
    """The run's frame ids as its source stage (ingest) recorded them, in shard order (the frame
    lists of its finished shards' manifest records under ``config.run.dir``, which a worker gets as
    the driver resolved it), or None outside a run (a ``config`` without a ``run`` section, or a run
    whose source stage has recorded nothing). The dataset adapter is never built here: on a worker
    that would read the dataset's index (a nuscenes-info ``.pkl``) once more. Cached per process by
    the run directory and the source stage's manifest folder's modification time."""
    run = getattr(config, "run", None)
    if run is None or not str(getattr(run, "dir", "")):
        return None
    from labelfactory.stages import all_stages
    from labelfactory.store.manifest import MANIFEST_DIR
    from labelfactory.store.run import RunStore

    source = next((name for name, st in all_stages().items() if st.kind == "source"), None)
    if source is None:
        return None
    store = RunStore(run.dir)
    try:
        stamp = (store.stage_dir(source) / MANIFEST_DIR).stat().st_mtime_ns
    except OSError:
        return None
    return list(_recorded_frames(str(store.root), source, stamp)) or None


@lru_cache(maxsize=8)
def _recorded_frames(root: str, source: str, stamp: int) -> tuple[str, ...]:
    from labelfactory.store.run import RunStore

    return tuple(RunStore(root).recorded_frames(source))


def _build(section, classes: tuple[str, ...], config) -> FileDetector:
    index = load_index(section.file, config.classes.vocabulary_obj())
    run_frames = _run_frames(config)
    if run_frames is not None:
        check_run_coverage(index, run_frames, section.file.min_frame_fraction)
    return FileDetector(index, classes)


def external_inputs(section) -> list[str]:
    """The imported detections file (or folder) and its image map."""
    return [p for p in (section.file.path, section.file.image_map) if p]


#: imported detections have had their detector's own NMS: none here unless detect2d.nms_iou is set.
BACKEND = Backend("file", _build, lambda section: metadata(section.file), FileConfig, external_inputs, nms_iou=1.0)

"""Readers of the imported-detection formats (see :mod:`labelfactory.detectors.file`).

Each reader validates its file and returns detections keyed by image key or ``(frame_id,
camera)``; every error names the file (and the entry) and says how to fix it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.detectors.base import Detections2D
from labelfactory.errors import ConfigError, DataError, SchemaError, UnknownClassError

#: Columns an imported Parquet file must have (the rest of DETECTIONS_2D is optional).
PARQUET_COLUMNS = ("frame_id", "camera", "x1", "y1", "x2", "y2", "class_name", "score")


@dataclass
class Rows:
    """Rows being collected: key (image key or (frame, camera)), box, score, class."""

    keys: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    scores: list = field(default_factory=list)
    classes: list = field(default_factory=list)

    def add(self, key, box, score, cls) -> None:
        self.keys.append(key)
        self.boxes.append(box)
        self.scores.append(score)
        self.classes.append(cls)

    def subset(self, index: list[int], keys: list) -> "Rows":
        """Rows ``index`` with new ``keys``."""
        return Rows(keys, [self.boxes[i] for i in index], [self.scores[i] for i in index],
                     [self.classes[i] for i in index])

    def grouped(self) -> dict[str, dict[str, Detections2D]]:
        """Rows keyed by ``(frame_id, camera)`` -> ``{frame_id: {camera: Detections2D}}``."""
        frames = np.array([k[0] for k in self.keys], dtype=object)
        cameras = np.array([k[1] for k in self.keys], dtype=object)
        return group_rows(frames, cameras, np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4),
                      np.asarray(self.scores, dtype=np.float64), np.asarray(self.classes, dtype=object))


class ClassResolver:
    """Source name -> class of ``vocabulary`` (None = explicitly ignored). ``vocabulary=None`` checks
    nothing: names come back mapped but unvalidated (for reading a file's metadata only)."""

    def __init__(self, mapping: dict[str, str], where: str, vocabulary: Vocabulary | None = NUSCENES):
        self.mapping = dict(mapping)
        self.where = where
        self.index = None if vocabulary is None else vocabulary.index
        for src, dst in self.mapping.items():
            if dst and self.index is not None and dst not in self.index:
                raise UnknownClassError(f"class_map maps {src!r} to unknown class {dst!r}", where=self.where,
                                        fix=f"map to one of {', '.join(self.index)} or to '' to ignore it")

    def __call__(self, name: str) -> str | None:
        if name in self.mapping:
            return self.mapping[name] or None
        if self.index is None:
            return name
        for candidate in (name, name.strip().lower().replace(" ", "_")):
            if candidate in self.index:
                return candidate
        raise UnknownClassError(f"category {name!r} is not a detection class", where=self.where,
                                fix="add it to detect2d.file.class_map (a class name, or '' to ignore it)")


# ----------------------------------------------------------------------------------------------
# image map


class ImageMap:
    """``image key -> (frame_id, camera)``, matched exactly or by base name."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        raw = read_json(self.path)
        if not isinstance(raw, dict):
            raise SchemaError("image map must be a JSON object {image: {frame_id, camera}}", where=self.path,
                              fix='write it like {"CAM_FRONT.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"}}')
        self.exact: dict[str, tuple[str, str]] = {}
        by_base: dict[str, list[tuple[str, str]]] = {}
        for key, value in raw.items():
            if not (isinstance(value, dict) and isinstance(value.get("frame_id"), str)
                    and isinstance(value.get("camera"), str)):
                raise SchemaError(f"image map entry {key!r} must be {{'frame_id': str, 'camera': str}}, got {value!r}",
                                  where=self.path, fix="give every image its frame_id and camera name")
            target = (value["frame_id"], value["camera"])
            self.exact[key] = target
            by_base.setdefault(Path(key).name, []).append(target)
        self.by_base = {k: v[0] for k, v in by_base.items() if len(set(v)) == 1}

    def lookup(self, key: str) -> tuple[str, str] | None:
        return self.exact.get(key) or self.by_base.get(Path(key).name)


def read_json(path: Path):
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise DataError("file not found", where=path, fix="check detect2d.file settings") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SchemaError(f"not valid JSON: {exc}", where=path, fix="re-export the file") from None


def check_box(box, score, where: Path, what: str, xywh: bool = False) -> tuple[list[float], float]:
    """Validate one box (``x1, y1, x2, y2``, or COCO ``x, y, w, h`` when ``xywh``) and score."""
    try:
        b = [float(v) for v in box]
        s = float(score)
    except (TypeError, ValueError):
        raise SchemaError(f"{what}: bbox {box!r} / score {score!r} are not numbers", where=where,
                          fix="each detection needs a 4-number bbox and a numeric score") from None
    if xywh and len(b) == 4:
        b = [b[0], b[1], b[0] + b[2], b[1] + b[3]]
    if len(b) != 4 or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
        raise DataError(f"{what}: bbox {b} is not a finite box with x2 > x1, y2 > y1", where=where,
                        fix="fix or drop this detection in the source file")
    if not (np.isfinite(s) and 0.0 <= s <= 1.0):
        raise DataError(f"{what}: score {s} is not in [0, 1]", where=where,
                        fix="export calibrated scores in [0, 1]")
    return b, s


# ----------------------------------------------------------------------------------------------
# formats


def read_coco(path: Path, resolve: ClassResolver) -> tuple[Rows, set[str]]:
    """Rows keyed by image key, and the set of image keys the file lists."""
    raw = read_json(path)
    images: dict = {}
    categories: dict = {}
    if isinstance(raw, dict):
        if "annotations" not in raw:
            raise SchemaError("COCO JSON object has no 'annotations' list", where=path,
                              fix="give a results list or an object with images, categories and annotations")
        results = raw["annotations"]
        try:
            images = _by_id(raw.get("images", []), "file_name", "image", path)
            categories = _by_id(raw.get("categories", []), "name", "category", path)
        except (KeyError, TypeError) as exc:
            raise SchemaError(f"COCO images need id/file_name and categories id/name ({exc!r})", where=path,
                              fix="re-export the COCO file") from None
    elif isinstance(raw, list):
        results = raw
    else:
        raise SchemaError("COCO JSON must be a results list or an object", where=path, fix="re-export the file")
    if not isinstance(results, list):
        raise SchemaError("COCO 'annotations' must be a list", where=path, fix="re-export the file")
    rows = Rows()
    listed = set(images.values())
    for k, det in enumerate(results):
        what = f"detection #{k}"
        if not isinstance(det, dict) or "bbox" not in det or "score" not in det:
            raise SchemaError(f"{what} needs bbox and score, got {det!r}"[:300], where=path,
                              fix="each result is {image_id, category_id, bbox: [x, y, w, h], score}")
        if "file_name" in det:
            image = str(det["file_name"])
        elif det.get("image_id") in images:
            image = images[det["image_id"]]
        elif isinstance(det.get("image_id"), str) and not images:
            image = det["image_id"]
        else:
            raise SchemaError(f"{what}: image_id {det.get('image_id')!r} is not in the file's images", where=path,
                              fix="include the 'images' list (id, file_name) or a file_name per result")
        if "category_name" in det:
            name = str(det["category_name"])
        elif det.get("category_id") in categories:
            name = categories[det["category_id"]]
        else:
            raise SchemaError(f"{what}: category_id {det.get('category_id')!r} has no name", where=path,
                              fix="include the 'categories' list (id, name) or a category_name per result")
        bbox = det["bbox"]
        if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
            raise SchemaError(f"{what}: bbox must be [x, y, w, h], got {bbox!r}", where=path, fix="re-export the file")
        box, score = check_box(bbox, det["score"], path, what, xywh=True)
        listed.add(image)
        cls = resolve(name)
        if cls is not None:
            rows.add(image, box, score, cls)
    return rows, listed


def _by_id(entries: list, field: str, what: str, path: Path) -> dict:
    """``id -> str(entry[field])`` of COCO ``images``/``categories``; an id listed twice is an error
    (the later entry would silently replace the earlier one)."""
    out: dict = {}
    for entry in entries:
        key, value = entry["id"], str(entry[field])
        if key in out:
            raise SchemaError(f"COCO {what} id {key!r} is listed twice ({out[key]!r} and {value!r})", where=path,
                              fix=f"give every {what} its own id (re-export the COCO file)")
        out[key] = value
    return out


def sam3_files(root: Path, image_map: ImageMap | None) -> list[tuple[Path, tuple[str, str] | None, str]]:
    """``(metadata file, (frame, camera) or None if unmatched, image key)`` of a SAM3 layout."""
    if not root.is_dir():
        raise DataError("SAM3 detections folder not found", where=root,
                        fix="point detect2d.file.path at the folder holding metadata/ (or per-frame folders)")
    if (root / "metadata").is_dir():
        if image_map is None:
            raise ConfigError("a single-frame SAM3 folder does not name its frame", where="detect2d.file.image_map",
                              fix='give an image map {"CAM_FRONT.json": {"frame_id": ..., "camera": "CAM_FRONT"}, ...} '
                                  "or use the <frame_id>/metadata/CAM_*.json layout")
        files = sorted((root / "metadata").glob("*.json"))
        out = [(f, image_map.lookup(f"metadata/{f.name}"), f.name) for f in files]
    else:
        files = sorted(root.glob("*/metadata/*.json"))
        out = []
        for f in files:
            key = f"{f.parent.parent.name}/metadata/{f.name}"
            target = image_map.lookup(key) if image_map is not None else (f.parent.parent.name, f.stem)
            out.append((f, target, key))
    if not out:
        raise DataError("no SAM3 metadata/*.json files", where=root,
                        fix="expected <path>/metadata/CAM_*.json or <path>/<frame_id>/metadata/CAM_*.json")
    return out


def sam3_class_mapping(folder: Path, root: Path) -> tuple[dict[str, str], dict[str, str]]:
    """(prompt -> class, class_id -> class) from class_mapping.json, if there is one."""
    for candidate in (folder / "class_mapping.json", root / "class_mapping.json"):
        if candidate.is_file():
            raw = read_json(candidate)
            if not isinstance(raw, dict):
                raise SchemaError("class_mapping.json must be a JSON object", where=candidate, fix="re-export it")
            prompts = raw.get("sam3_prompt_to_nuscenes", {})
            ids = raw.get("class_id_to_name", {})
            if not (isinstance(prompts, dict) and isinstance(ids, dict)):
                raise SchemaError("sam3_prompt_to_nuscenes / class_id_to_name must be objects", where=candidate,
                                  fix="re-export it")
            return {str(k): str(v) for k, v in prompts.items()}, {str(k): str(v) for k, v in ids.items()}
    return {}, {}


def read_sam3(root: Path, image_map: ImageMap | None, class_map: dict[str, str], vocabulary: Vocabulary | None = NUSCENES):
    """SAM3 metadata -> (rows keyed by (frame, camera), covered (frame, camera) pairs, unmatched
    file keys, the metadata files read)."""
    rows = Rows()
    listed: set[tuple[str, str]] = set()
    unmatched: list[str] = []
    files = sam3_files(root, image_map)
    for path, target, key in files:
        if target is None:
            unmatched.append(key)
            continue
        listed.add(target)
        prompts, ids = sam3_class_mapping(path.parent.parent, root)
        resolve = ClassResolver({**prompts, **class_map}, str(path), vocabulary)
        raw = read_json(path)
        if not isinstance(raw, dict) or not isinstance(raw.get("instances"), list):
            raise SchemaError("SAM3 metadata must be an object with an 'instances' list", where=path,
                              fix="re-export the SAM3 metadata for this camera")
        for k, inst in enumerate(raw["instances"]):
            what = f"instance #{k}"
            if not isinstance(inst, dict) or not {"class_name", "score", "bbox"} <= set(inst):
                raise SchemaError(f"{what} needs class_name, score and bbox [x1, y1, x2, y2]", where=path,
                                  fix="re-export the SAM3 metadata for this camera")
            bbox = inst["bbox"]
            if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
                raise SchemaError(f"{what}: bbox must be [x1, y1, x2, y2], got {bbox!r}", where=path,
                                  fix="re-export the SAM3 metadata for this camera")
            box, score = check_box(bbox, inst["score"], path, what)
            cls = resolve(str(inst["class_name"]))
            if "class_id" in inst and str(inst["class_id"]) in ids and cls is not None:
                if resolve(ids[str(inst["class_id"])]) != cls:
                    raise DataError(f"{what}: class_name {inst['class_name']!r} disagrees with class_id "
                                    f"{inst['class_id']} ({ids[str(inst['class_id'])]!r} in class_mapping.json)",
                                    where=path, fix="re-export the metadata with a matching class_mapping.json")
            if cls is not None:
                rows.add(target, box, score, cls)
    return rows, listed, unmatched, [f for f, _, _ in files]


def read_parquet(path: Path, resolve: ClassResolver):
    """detections_2d Parquet (file or shard folder) -> (``{frame: {camera: Detections2D}}``,
    the single ``(detector, detector_version)`` of the source or None, whether it is simulated)."""
    import pyarrow as pa
    import pyarrow.dataset as ds

    if not path.exists():
        raise DataError("Parquet detections not found", where=path, fix="check detect2d.file.path")
    try:
        table = ds.dataset(str(path), format="parquet").to_table()
    except (pa.ArrowInvalid, OSError) as exc:
        raise SchemaError(f"not a readable Parquet file/folder: {exc}", where=path,
                          fix="point detect2d.file.path at detect2d Parquet shards") from None
    missing = [c for c in PARQUET_COLUMNS if c not in table.column_names]
    if missing:
        raise SchemaError(f"Parquet detections lack columns {missing} (have {table.column_names})", where=path,
                          fix="write them in the detections_2d schema (labelfactory.schemas.DETECTIONS_2D)")
    try:
        cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in PARQUET_COLUMNS}
        boxes = np.stack([cols[c].astype(np.float64) for c in ("x1", "y1", "x2", "y2")], axis=1)
        scores = cols["score"].astype(np.float64)
    except (TypeError, ValueError, pa.ArrowInvalid) as exc:
        raise SchemaError(f"Parquet detections have non-numeric box/score columns ({exc})", where=path,
                          fix="write them in the detections_2d schema") from None
    bad = (~np.all(np.isfinite(boxes), axis=1) | (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])
           | ~np.isfinite(scores) | (scores < 0) | (scores > 1))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataError(f"{int(bad.sum())} rows have invalid boxes or scores (first: row {k}, box "
                        f"{boxes[k].tolist()}, score {scores[k]})", where=path, fix="fix or drop those rows")
    names = {n: resolve(str(n)) for n in set(cols["class_name"].tolist())}
    classes = np.array([names[n] for n in cols["class_name"]], dtype=object)
    keep = np.array([c is not None for c in classes], dtype=bool)
    groups = group_rows(cols["frame_id"][keep].astype(object), cols["camera"][keep].astype(object), boxes[keep],
                    scores[keep], classes[keep])
    detectors = set()
    if "detector" in table.column_names and "detector_version" in table.column_names and table.num_rows:
        detectors = set(zip(table.column("detector").to_pylist(), table.column("detector_version").to_pylist()))
    simulated = any(name == "simulated" for name, _ in detectors) or (
        (table.schema.metadata or {}).get(b"labelfactory.simulated") == b"true")
    return groups, (next(iter(detectors)) if len(detectors) == 1 else None), simulated


# ----------------------------------------------------------------------------------------------
# grouping


def group_rows(frames: np.ndarray, cameras: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
               classes: np.ndarray) -> dict[str, dict[str, Detections2D]]:
    """Rows (N,) each -> ``{frame_id: {camera: Detections2D}}``, rows kept in file order."""
    out: dict[str, dict[str, Detections2D]] = {}
    if len(frames) == 0:
        return out
    keys = np.char.add(np.char.add(frames.astype(str), "\x00"), cameras.astype(str))
    uniq, inverse = np.unique(keys, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(uniq) + 1))
    for g in range(len(uniq)):
        idx = order[bounds[g]:bounds[g + 1]]
        frame_id, camera = str(frames[idx[0]]), str(cameras[idx[0]])
        out.setdefault(frame_id, {})[camera] = Detections2D.for_camera(camera, boxes[idx], scores[idx], classes[idx])
    return out

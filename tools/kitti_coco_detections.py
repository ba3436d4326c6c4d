"""Write COCO detection results for a KITTI object folder from its ``label_2`` 2D boxes.

A stand-in for a real 2D detector, so the KITTI example runs from a fresh clone: every labelled
object (``DontCare`` excluded) becomes one COCO result with its ``label_2`` pixel box
``(x1, y1, x2, y2)`` as ``bbox = [x, y, w, h]``, its KITTI type mapped to a COCO category name
(``Car``/``Van`` -> car, ``Truck`` -> truck, ``Pedestrian``/``Person_sitting`` -> person,
``Cyclist`` -> bicycle, ``Tram`` -> train, ``Misc`` -> "misc") and a score that falls with the
occlusion level (0.9, 0.7, 0.5, 0.3 for occluded = 0..3). Also writes the image map that ties
``image_2/<id>.png`` to frame ``<id>``, camera ``CAM2``. Output order and bytes are deterministic.

    python tools/kitti_coco_detections.py tests/fixtures/real/kitti configs/examples/kitti
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: KITTI label type -> COCO category name of the results file.
COCO_NAME = {"Car": "car", "Van": "car", "Truck": "truck", "Pedestrian": "person", "Person_sitting": "person",
             "Cyclist": "bicycle", "Tram": "train", "Misc": "misc"}
SCORE_BY_OCCLUSION = (0.9, 0.7, 0.5, 0.3)
CAMERA = "CAM2"


def coco_results(root: Path) -> tuple[dict, dict]:
    """(COCO results object, image map) for every ``label_2/*.txt`` under ``root/training``."""
    labels = sorted((root / "training" / "label_2").glob("*.txt"))
    if not labels:
        raise SystemExit(f"{root}: no training/label_2/*.txt; pass a KITTI object root (the folder holding training/)")
    names = sorted(set(COCO_NAME.values()))
    categories = [{"id": i + 1, "name": n} for i, n in enumerate(names)]
    cat_id = {n: i + 1 for i, n in enumerate(names)}
    images, annotations, image_map = [], [], {}
    for image_id, path in enumerate(labels, start=1):
        file_name = f"image_2/{path.stem}.png"
        images.append({"id": image_id, "file_name": file_name})
        image_map[file_name] = {"frame_id": path.stem, "camera": CAMERA}
        for line_no, line in enumerate(path.read_text().splitlines(), start=1):
            f = line.split()
            if not f or f[0] == "DontCare":
                continue
            if f[0] not in COCO_NAME or len(f) < 15:
                raise SystemExit(f"{path}:{line_no}: not a KITTI object label line: {line!r}")
            x1, y1, x2, y2 = (float(v) for v in f[4:8])
            occluded = min(max(int(float(f[2])), 0), 3)
            annotations.append({"image_id": image_id, "category_id": cat_id[COCO_NAME[f[0]]],
                                "bbox": [round(x1, 2), round(y1, 2), round(x2 - x1, 2), round(y2 - y1, 2)],
                                "score": SCORE_BY_OCCLUSION[occluded]})
    return {"images": images, "categories": categories, "annotations": annotations}, image_map


def write(root: Path, out: Path) -> tuple[Path, Path]:
    """Write ``out/coco_detections.json`` and ``out/image_map.json``; returns both paths."""
    results, image_map = coco_results(root)
    out.mkdir(parents=True, exist_ok=True)
    paths = out / "coco_detections.json", out / "image_map.json"
    for p, obj in zip(paths, (results, image_map)):
        p.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="KITTI object root (holds training/label_2)")
    ap.add_argument("out", type=Path, help="folder for coco_detections.json and image_map.json")
    args = ap.parse_args()
    for p in write(args.root, args.out):
        print(f"wrote {p}")


if __name__ == "__main__":
    main()

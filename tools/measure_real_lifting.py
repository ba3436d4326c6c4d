"""Measure 3D lifting on the real frames: fnp / default GBS and discovery, per frame and in total.

Sources of 2D boxes: the nuScenes demo frame's GT-derived ``cam_instances`` (the yardstick
setting), the same frame's real SAM3 detections, and the KITTI frames' ``label_2`` 2D boxes.

Matching is nuScenes-style: proposals by descending score, each takes the nearest unmatched GT
box of its class by BEV centre distance if closer than the threshold. Printed per setting:
``R@d`` recall at d = 0.5, 1, 2, 4 m (of all GT boxes of the frames); ``IoU`` the mean 3D IoU
over *all* GT boxes with their match at 2 m (0 when unmatched - the yardstick's convention);
``IoU|m`` the same over matched boxes only; ``ctr``, ``size``, ``yaw`` mean BEV centre error (m),
nuScenes scale error (1 - aligned IoU) and heading error (rad, 2 pi period) of the 2 m matches;
``yaw|pi`` the heading error modulo pi (the box axis: what LiDAR geometry can tell) and
``flip`` the share of 2 m matches whose axis is right (error modulo pi below pi / 4) but whose
heading points backwards (the front / back choice, which the lifting makes from the ego's
forward direction only); ``t/frame`` wall time of one lifting call (ground estimation
included), best of ``--repeat``, one core.

    OMP_NUM_THREADS=1 .venv/bin/python tools/measure_real_lifting.py [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.frame import Frame
from labelfactory.geometry.iou import iou_3d
from labelfactory.lifting import DiscoveryConfig, GBSConfig, discover_frame, lift_frame
from labelfactory.schemas import DETECTIONS_2D

THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
#: The real frames shared next to the checkout (``<repo>/../shared/data/real``); ``--data`` overrides it.
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def detections_table(frame_id: str, dets: list[dict]) -> pa.Table:
    """detect2d rows from dicts with camera, x1, y1, x2, y2, class_name and optional score."""
    rows = [{"det_id": f"{frame_id}:{d['camera']}:{k}", "frame_id": frame_id, "camera": d["camera"],
             "x1": float(d["x1"]), "y1": float(d["y1"]), "x2": float(d["x2"]), "y2": float(d["y2"]),
             "class_name": d["class_name"], "score": float(d.get("score", 1.0)),
             "detector": "measure", "detector_version": "0"} for k, d in enumerate(dets)]
    return pa.Table.from_pylist(rows, schema=DETECTIONS_2D)


def sam3_detections(folder: Path) -> list[dict]:
    """The SAM3 metadata of the nuScenes demo frame (``sam3/metadata/CAM_*.json``)."""
    mapping = json.loads((folder / "class_mapping.json").read_text())["sam3_prompt_to_nuscenes"]
    out = []
    for path in sorted((folder / "metadata").glob("CAM_*.json")):
        for inst in json.loads(path.read_text())["instances"]:
            name = mapping.get(inst["class_name"], inst["class_name"])
            x1, y1, x2, y2 = inst["bbox"]
            out.append({"camera": path.stem, "x1": x1, "y1": y1, "x2": x2, "y2": y2,
                        "class_name": name, "score": inst["score"]})
    return out


@dataclass
class Tally:
    """Accumulated matching statistics of one (source, method) setting."""

    n_gt: int = 0
    hits: dict[float, int] = field(default_factory=lambda: {t: 0 for t in THRESHOLDS})
    ious: list[float] = field(default_factory=list)
    centre: list[float] = field(default_factory=list)
    size: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    yaw_pi: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)

    def add(self, other: "Tally") -> None:
        self.n_gt += other.n_gt
        for t in THRESHOLDS:
            self.hits[t] += other.hits[t]
        for name in ("ious", "centre", "size", "yaw", "yaw_pi", "seconds"):
            getattr(self, name).extend(getattr(other, name))

    def line(self, label: str) -> str:
        rec = " ".join(f"{self.hits[t] / max(self.n_gt, 1):.3f}" for t in THRESHOLDS)
        iou_all = sum(self.ious) / max(self.n_gt, 1)
        mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
        axis_ok = [y for y, p in zip(self.yaw, self.yaw_pi) if p < np.pi / 4]
        flip = float(np.mean([y > np.pi / 2 for y in axis_ok])) if axis_ok else float("nan")
        return (f"{label:34s} {self.n_gt:4d}  {rec}  {iou_all:.3f}  {mean(self.ious):.3f}  "
                f"{mean(self.centre):.2f}  {mean(self.size):.2f}  {mean(self.yaw):.2f}  {mean(self.yaw_pi):.2f}    "
                f"{flip:.2f}  {mean(self.seconds):7.3f}")


HEADER = (f"{'setting':34s} {'GT':>4s}  R@0.5 R@1   R@2   R@4    IoU    IoU|m  ctr   size  yaw   yaw|pi  flip  t/frame")


def evaluate(frame: Frame, props: pa.Table) -> Tally:
    """Greedy class-aware BEV-centre matching of proposals to the frame's GT."""
    gt = frame.gt
    tally = Tally(n_gt=len(gt))
    if props.num_rows == 0 or len(gt) == 0:
        return tally
    p = props.to_pydict()
    boxes = np.stack([np.asarray(p[c], dtype=np.float64) for c in ("x", "y", "z", "l", "w", "h", "yaw")], axis=1)
    order = np.argsort(-np.asarray(p["score"]), kind="stable")
    classes = np.asarray(p["class_name"], dtype=object)
    for t in THRESHOLDS:
        taken = np.zeros(len(gt), dtype=bool)
        for i in order:
            d = np.hypot(gt.boxes[:, 0] - boxes[i, 0], gt.boxes[:, 1] - boxes[i, 1])
            d[(gt.classes != classes[i]) | taken] = np.inf
            j = int(np.argmin(d))
            if d[j] < t:
                taken[j] = True
                tally.hits[t] += 1
                if t == 2.0:
                    g, b = gt.boxes[j], boxes[i]
                    tally.ious.append(float(iou_3d(b[None], g[None])[0, 0]))
                    tally.centre.append(float(d[j]))
                    inter = np.prod(np.minimum(g[3:6], b[3:6]))
                    tally.size.append(float(1.0 - inter / (np.prod(g[3:6]) + np.prod(b[3:6]) - inter)))
                    dyaw = (b[6] - g[6] + np.pi) % (2 * np.pi) - np.pi
                    tally.yaw.append(float(abs(dyaw)))
                    tally.yaw_pi.append(float(abs((b[6] - g[6] + np.pi / 2) % np.pi - np.pi / 2)))
    return tally


def run(frame: Frame, dets: pa.Table, method: str) -> tuple[pa.Table, float]:
    points = frame.points()
    start = time.perf_counter()
    if method == "discovery":
        props = discover_frame(points, frame.cameras, dets, DiscoveryConfig())
    else:
        props = lift_frame(points, frame.cameras, dets, GBSConfig(preset=method, nms_2d_iou=1.0),
                           lidar2ego=frame.lidar2ego)
    return props, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder holding nuscenes_demo/ and kitti/")
    parser.add_argument("--repeat", type=int, default=3, help="timing: best of this many runs")
    args = parser.parse_args()
    if not (args.data / "nuscenes_demo").is_dir():
        parser.error(f"{args.data} holds no nuscenes_demo/: pass --data DIR, the folder holding nuscenes_demo/ and kitti/ "
                     "(tests/fixtures/real is a smaller copy: no SAM3, two KITTI frames)")

    settings: list[tuple[str, Frame, pa.Table]] = []
    nus = make_adapter(DatasetConfig(kind="nuscenes-info", root=str(args.data / "nuscenes_demo")))
    for fid in nus.list_frames():
        frame = nus.load(fid)
        settings.append(("nuScenes cam_instances", frame, detections_table(fid, nus.annotations_2d(fid))))
        sam3 = args.data / "nuscenes_demo" / "sam3"
        if sam3.is_dir():
            settings.append(("nuScenes SAM3", frame, detections_table(fid, sam3_detections(sam3))))
    kitti = make_adapter(DatasetConfig(kind="kitti", root=str(args.data / "kitti")))
    for fid in kitti.list_frames():
        settings.append((f"KITTI label_2", kitti.load(fid), detections_table(fid, kitti.annotations_2d(fid))))

    print("fnp runs without its class-wise 2D NMS (nms_2d_iou=1.0), as in the yardstick.")
    print(HEADER)
    for method in ("fnp", "default", "discovery"):
        totals: dict[str, Tally] = {}
        for source, frame, dets in settings:
            best = None
            for _ in range(max(args.repeat, 1)):
                props, secs = run(frame, dets, method)
                best = secs if best is None else min(best, secs)
            tally = evaluate(frame, props)
            tally.seconds.append(best)
            print(tally.line(f"{method} | {source} {frame.frame_id[:8]}"))
            totals.setdefault(source, Tally()).add(tally)
        for source, tally in totals.items():
            print(tally.line(f"{method} | {source} TOTAL"))
        print()


if __name__ == "__main__":
    main()

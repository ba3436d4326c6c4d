"""What detect2d drops on the way is counted per reason and class: classes in neither list of the
split, boxes clipped to nothing, the score floor, the 2D NMS. ``finalize`` reports them; the stage
hands them to ``ctx.count_dropped``; ``run`` and ``status`` print them (a KITTI run whose imported
detections hold a class of neither list)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq

from labelfactory.detectors.base import CLIPPED, NMS, NOT_IN_SPLIT, Detections2D, finalize
from labelfactory.runtime.stage import FrameContext
from labelfactory.stages.detect2d import Detect2DConfig, run_frame
from tests.detect2d.helpers import camera, frame, run_config
from tests.distributed.pipeline import invoke

KITTI_EXAMPLE = Path("configs/examples/kitti.toml")


class _Canned:
    """A detector returning fixed detections (the stage's ``state``)."""

    name, version, apply_nms = "canned", "1", True

    def __init__(self, dets: Detections2D, classes: tuple[str, ...]):
        self.dets, self.classes = dets, classes

    def detect(self, fr):
        return self.dets


def _dets() -> Detections2D:
    boxes = [[10, 10, 60, 60], [12, 10, 62, 60],   # two overlapping cars: NMS drops the weaker
             [100, 100, 150, 150],                  # a car under the score floor
             [900, 10, 950, 60],                    # a car wholly right of the 800 px image: clipped away
             [10, 200, 60, 260], [300, 300, 340, 340], [400, 10, 420, 30]]  # 2 trucks (not in split), a bus
    return Detections2D(["CAM_FRONT"] * 7, boxes, [0.9, 0.8, 0.05, 0.9, 0.9, 0.7, 0.6],
                        ["car", "car", "car", "car", "truck", "truck", "bus"])


def test_finalize_reports_every_drop_per_reason_and_class():
    counted: Counter = Counter()
    out = finalize(_dets(), frame(), min_score=0.1, nms_iou=0.5, classes=("car", "bus"),
                   count=lambda reason, cls, n: counted.update({(reason, cls): n}))
    assert sorted(out.class_names.tolist()) == ["bus", "car"]
    assert counted == {(NOT_IN_SPLIT, "truck"): 2, (CLIPPED, "car"): 1, ("score<0.1", "car"): 1, (NMS, "car"): 1}
    assert len(out) + sum(counted.values()) == len(_dets())


def test_the_stage_counts_into_its_context_and_keeps_the_same_rows():
    cfg = Detect2DConfig(min_score=0.1, nms_iou=0.5)
    config = run_config(seen=["car"], unseen=["bus"])
    ctx = FrameContext("f0", frame(), cfg, config, {}, {}, _Canned(_dets(), ("car", "bus")))
    table = run_frame(ctx)
    assert table.num_rows == 2 and dict(ctx.dropped) == {
        (NOT_IN_SPLIT, "truck"): 2, (CLIPPED, "car"): 1, ("score<0.1", "car"): 1, (NMS, "car"): 1}
    file_cfg = Detect2DConfig(backend="file")  # imported detections: no NMS unless configured
    ctx = FrameContext("f0", frame(), file_cfg, config, {}, {}, _Canned(_dets(), ("car", "bus")))
    assert run_frame(ctx).num_rows == 3 and (NMS, "car") not in ctx.dropped


def _kitti_with_a_truck(tmp_path: Path) -> Path:
    """The KITTI example's COCO detections plus two trucks (in neither list of its split) and a car
    scoring under ``min_score``."""
    coco = json.loads(Path("configs/examples/kitti/coco_detections.json").read_text())
    truck = next(c["id"] for c in coco["categories"] if c["name"] == "truck")
    car = next(c["id"] for c in coco["categories"] if c["name"] == "car")
    coco["annotations"] += [{"image_id": 1, "category_id": truck, "bbox": [500, 150, 120, 80], "score": 0.8},
                            {"image_id": 2, "category_id": truck, "bbox": [600, 160, 100, 70], "score": 0.6},
                            {"image_id": 2, "category_id": car, "bbox": [50, 180, 60, 40], "score": 0.05}]
    path = tmp_path / "coco.json"
    path.write_text(json.dumps(coco))
    return path


def test_kitti_detections_of_a_class_in_neither_list_are_counted_by_run_and_status(tmp_path):
    sets = ["--set", f'run.dir="{tmp_path / "run"}"', "--set", f'detect2d.file.path="{_kitti_with_a_truck(tmp_path)}"']
    result = invoke("run", "-c", str(KITTI_EXAMPLE), *sets, "--until", "detect2d")
    assert result.exit_code == 0, result.output
    line = "detect2d: dropped 3 (not in split: truck 2; score<0.1: car 1)"
    assert f"  {line}" in result.output.splitlines(), result.output
    status = invoke("status", "-c", str(KITTI_EXAMPLE), *sets)
    assert status.exit_code == 0 and line in status.output.splitlines(), status.output
    meta = pq.read_schema(next((tmp_path / "run" / "detect2d").glob("part-*.parquet"))).metadata
    assert json.loads(meta[b"labelfactory.dropped"]) == {"not in split": {"truck": 2}, "score<0.1": {"car": 1}}


def test_a_run_that_drops_nothing_prints_no_drop_line(tmp_path):
    result = invoke("run", "-c", str(KITTI_EXAMPLE), "--set", f'run.dir="{tmp_path / "run"}"', "--until", "detect2d")
    assert result.exit_code == 0, result.output
    assert "dropped" not in result.output
    shards = list((tmp_path / "run" / "detect2d").glob("part-*.parquet"))
    assert shards and all(b"labelfactory.dropped" not in pq.read_schema(p).metadata for p in shards)

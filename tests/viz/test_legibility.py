"""What a user reads off a render: legend counts equal the boxes drawn, names do not overprint,
camera PNGs are at least 640 px wide, and the ego arrow points where the vehicle drives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labelfactory.config import load_config
from labelfactory.data.adapters import make_adapter
from labelfactory.viz import bev as bev_module
from labelfactory.viz.bev import BevView, ego_arrow, render_bev
from labelfactory.viz.camera import MIN_WIDTH_PX
from labelfactory.viz.draw import LabelPlacer
from labelfactory.viz.frames import render_frame
from tests.conftest import REPO


def _fixture_frame(example: str):
    """The first real frame of an example config (its dataset root made absolute)."""
    path = REPO / "configs" / "examples" / f"{example}.toml"
    cfg = load_config(path, [f'dataset.root="{REPO / load_config(path).dataset.root}"'])
    adapter = make_adapter(cfg.dataset)
    return adapter.load(adapter.list_frames()[0])


def test_bev_legend_counts_the_boxes_drawn(tmp_path, monkeypatch):
    seen: list[dict] = []
    real = bev_module.legend_entries
    monkeypatch.setattr(bev_module, "legend_entries", lambda counts: seen.append(dict(counts)) or real(counts))
    gt = np.array([[5.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [-8.0, 3.0, 0.0, 4.0, 2.0, 1.5, 0.0],
                   [90.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])  # the third is outside a 30 m map
    labels = np.array([[200.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], [2.0, 2.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    render_bev(None, gt, ["car"] * 3, labels, ["truck"] * 2, ["gbs", "gbs"], tmp_path / "b.png", range_m=30.0)
    assert seen == [{"gt": 2, "gbs": 1}]


def test_names_never_overprint_and_what_does_not_fit_is_counted():
    img = np.zeros((120, 200, 3), np.uint8)
    placer = LabelPlacer(img, 0.4)
    placed = [placer.place("pedestrian", (60, 60), (0, 0, 255)) for _ in range(30)]
    rects = placer.placed
    assert sum(placed) == len(rects) and placer.skipped == 30 - len(rects) > 0 and len(rects) > 3
    for i, a in enumerate(rects):
        assert 0 <= a[0] and 0 <= a[1] and a[2] <= 200 and a[3] <= 120
        for b in rects[i + 1:]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)


def test_camera_pngs_are_at_least_640_px_wide_by_default(tmp_path):
    frame = _fixture_frame("kitti")  # 1242 px images: the default half scale would give 621
    paths = render_frame(frame, None, tmp_path)
    cams = [cv2.imread(str(p)) for p in paths[1:]]
    assert cams and all(img.shape[1] >= MIN_WIDTH_PX for img in cams)


@pytest.mark.parametrize("example", ["kitti", "nuscenes"])
def test_the_ego_arrow_points_along_the_vehicle_forward_axis(example):
    frame = _fixture_frame(example)
    front = next(c for c in frame.cameras if c.name in ("CAM2", "CAM_FRONT"))
    axis = (np.linalg.inv(front.lidar2cam)[:3, :3] @ [0.0, 0.0, 1.0])[:2]  # the front camera looks ahead
    view = BevView(30.0, 8.0)
    base, tip = ego_arrow(view, frame.lidar2ego)
    du, dv = (tip - base).astype(float)
    drawn = np.array([-dv, -du])  # pixels -> lidar (x up, y left)
    cos = drawn @ axis / np.linalg.norm(drawn) / np.linalg.norm(axis)
    assert cos > 0.98, (example, drawn, axis)

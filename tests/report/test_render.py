"""write_report / print_report: files exist, JSON round-trips, detector and SIMULATED banner shown."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
from rich.console import Console

from labelfactory.classes import SPLITS
from labelfactory.report import SIMULATED_BANNER, print_report, proposal_report, read_report, write_report

from .helpers import as_proposals, empty_proposals, gt_table


def _report(proposals=None, **kw):
    gt = gt_table()
    return proposal_report(gt, as_proposals(gt) if proposals is None else proposals, SPLITS["novel4"],
                           frames=["f0", "f1", "f2"], **kw)


def test_outputs_exist_and_json_round_trips(tmp_path):
    report = _report(detector="hf:owlv2")
    pts = np.random.default_rng(0).uniform(-30, 30, (500, 4)).astype(np.float32)
    paths = write_report(report, tmp_path / "rep", "GBS on tiny", ["first run"], points=pts)
    assert {"markdown", "json", "recall_vs_distance", "bev"} <= set(paths)
    for key in ("recall_vs_distance", "bev"):
        img = cv2.imread(str(paths[key]))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    payload = json.loads(paths["json"].read_text())
    assert payload["title"] == "GBS on tiny" and payload["simulated_2d_detections"] is False
    back = read_report(paths["json"])
    assert back.to_dict() == {k: v for k, v in payload.items() if k not in ("title", "simulated_2d_detections")}
    assert back.class_quality("car").ap_center == report.class_quality("car").ap_center
    assert back.notes == ["first run"] and report.notes == []  # the caller's report is not mutated
    md = paths["markdown"].read_text()
    assert "Detector: hf:owlv2" in md and SIMULATED_BANNER not in md
    assert "| car | seen | 6 | 6 |" in md and "(recall_vs_distance.png)" in md and f"({paths['bev'].name})" in md


def test_simulated_banner_from_notes(tmp_path):
    paths = write_report(_report(), tmp_path, "sim", ["2D detections: SIMULATED from GT"])
    md = paths["markdown"].read_text()
    assert SIMULATED_BANNER in md.split("\n- Detector")[0]  # at the top, before everything else
    assert json.loads(paths["json"].read_text())["simulated_2d_detections"] is True
    buf = io.StringIO()
    print_report(read_report(paths["json"]), "sim", console=Console(file=buf, width=250))
    out = buf.getvalue()
    assert SIMULATED_BANNER in out and "Detector: not stated" in out and "[all]" in out


def test_empty_report_renders(tmp_path):
    paths = write_report(_report(empty_proposals()), tmp_path, "empty", [], embed=[])
    assert paths["markdown"].exists() and read_report(paths["json"]).num_proposals == 0


def test_embeds_frames(tmp_path):
    png = tmp_path / "f0_bev.png"
    cv2.imwrite(str(png), np.zeros((8, 8, 3), np.uint8))
    paths = write_report(_report(), tmp_path / "rep", "t", [], embed=[png])
    assert paths["embed_0"] == tmp_path / "rep" / "frames" / "f0_bev.png" and paths["embed_0"].exists()
    assert "(frames/f0_bev.png)" in paths["markdown"].read_text()

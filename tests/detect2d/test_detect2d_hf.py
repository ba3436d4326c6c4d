"""hf backend on tiny random OWLv2 / OWL-ViT / Grounding DINO checkpoints (built offline by conftest)."""

from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from labelfactory.detectors.hf import HFConfig, HFDetector
from labelfactory.errors import ConfigError, DataError
from labelfactory.stages.detect2d import Detect2DConfig, detector_metadata, prompted_classes
from tests.detect2d.helpers import (assert_valid_detections, boxes_of, camera, detect, frame, max_same_group_iou,
                                    run_config, write_images)

W, H = 160, 90
CAMS = ("CAM_FRONT", "CAM_LEFT", "CAM_BACK")
MODEL_TYPES = ("owlv2", "owlvit", "grounding-dino")


@pytest.fixture
def image_frame(tmp_path):
    paths = write_images(tmp_path, list(CAMS), W, H)
    cams = tuple(camera(name, yaw, W, H, focal=100.0, image_path=p)
                 for name, yaw, p in zip(CAMS, (0.0, np.pi / 2, np.pi), paths))
    return frame(cameras=cams, frame_id="img0")


def hf_cfg(path, **kw) -> Detect2DConfig:
    nms_iou = kw.pop("nms_iou", 0.5)
    hf = dict(model_path=str(path), box_threshold=0.0, text_threshold=0.0)
    hf.update(kw)
    return Detect2DConfig(backend="hf", min_score=0.0, nms_iou=nms_iou, hf=HFConfig(**hf))


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_hf_backend_runs_through_the_stage(tiny_models, image_frame, model_type):
    path = tiny_models[model_type]
    config = run_config()
    raw = detect(image_frame, hf_cfg(path, nms_iou=1.0), config)
    table = detect(image_frame, hf_cfg(path), config)
    for t in (raw, table):
        assert_valid_detections(t, image_frame, classes=prompted_classes(config))
        assert set(t.column("camera").to_pylist()) == set(CAMS)
        assert set(t.column("detector").to_pylist()) == {f"hf:{model_type}"}
        assert t.column("detector_version").to_pylist()[0].startswith(f"{model_type}@")
    assert raw.num_rows >= table.num_rows > 0 and max_same_group_iou(table) <= 0.5
    assert table.equals(detect(image_frame, hf_cfg(path), config))  # deterministic


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_batching_over_cameras_does_not_change_results(tiny_models, image_frame, model_type):
    tables = [detect(image_frame, hf_cfg(tiny_models[model_type], nms_iou=1.0, batch_size=b)) for b in (1, 2, 3)]
    for t in tables[1:]:
        assert t.num_rows == tables[0].num_rows
        assert t.column("det_id").to_pylist() == tables[0].column("det_id").to_pylist()
        assert t.column("class_name").to_pylist() == tables[0].column("class_name").to_pylist()
        np.testing.assert_allclose(boxes_of(t), boxes_of(tables[0]), atol=1e-2)


def test_only_the_split_classes_are_prompted(tiny_models, image_frame):
    config = run_config("custom", seen=["car"], unseen=["traffic_cone"])
    for model_type in MODEL_TYPES:
        table = detect(image_frame, hf_cfg(tiny_models[model_type]), config)
        assert set(table.column("class_name").to_pylist()) <= {"car", "traffic_cone"} and table.num_rows


def test_thresholds_filter(tiny_models, image_frame):
    path = tiny_models["owlv2"]
    loose = detect(image_frame, hf_cfg(path, nms_iou=1.0))
    cut = float(np.median(loose.column("score").to_numpy()))
    strict = detect(image_frame, hf_cfg(path, nms_iou=1.0, box_threshold=cut))
    assert 0 < strict.num_rows < loose.num_rows and min(strict.column("score").to_pylist()) > cut - 1e-6


# ------------------------------------------------------------------ post-processing on known outputs


class CannedModel:
    """Stands in for the network only: returns fixed logits / boxes for every image of the batch,
    so the real processor post-processing and class mapping are checked against known values."""

    def __init__(self, logits, boxes):
        import torch

        self.logits, self.boxes = torch.tensor(logits, dtype=torch.float32), torch.tensor(boxes, dtype=torch.float32)

    def __call__(self, pixel_values, **_):
        b = pixel_values.shape[0]
        return SimpleNamespace(logits=self.logits.expand(b, *self.logits.shape),
                               pred_boxes=self.boxes.expand(b, *self.boxes.shape))


@pytest.mark.parametrize("model_type, expected", [
    ("owlv2", [60, 30, 100, 50]),       # OWLv2 pads to a square: boxes are fractions of max(h, w) = 160
    ("owlvit", [60, 16.875, 100, 28.125]),  # OWL-ViT: fractions of (w, h)
])
def test_owl_boxes_scale_to_the_original_image_and_labels_map_to_classes(tiny_models, image_frame, model_type, expected):
    classes = ("car", "bus", "traffic_cone")
    det = HFDetector(HFConfig(model_path=str(tiny_models[model_type]), box_threshold=0.3,
                              prompt_templates=["a photo of a {name}", "a {name}"]), classes)
    assert det.queries.queries[2:4] == ("a photo of a bus", "a bus")
    logits = np.full((2, 6), -10.0)
    logits[0, 3] = 2.0  # patch box 0 matches query 3 = "a bus"
    det.model = CannedModel(logits, [[0.5, 0.25, 0.25, 0.125], [0.1, 0.1, 0.1, 0.1]])
    dets = det.detect(image_frame)
    assert len(dets) == 3 and set(dets.class_names) == {"bus"} and list(dets.cameras) == list(CAMS)
    np.testing.assert_allclose(dets.boxes, [expected] * 3, atol=1e-3)
    np.testing.assert_allclose(dets.scores, 1 / (1 + np.exp(-2.0)), atol=1e-6)


def test_nms_is_per_camera_and_class(tiny_models, image_frame):
    det = HFDetector(HFConfig(model_path=str(tiny_models["owlvit"]), box_threshold=0.3, prompt_templates=["a {name}"]),
                     ("car", "bus"))
    logits = np.full((3, 2), -10.0)
    logits[0, 0], logits[1, 0], logits[2, 1] = 2.0, 1.0, 1.5  # car, a shifted car, a bus on the first car
    det.model = CannedModel(logits, [[0.5, 0.5, 0.4, 0.4], [0.52, 0.5, 0.4, 0.4], [0.5, 0.5, 0.4, 0.4]])
    cfg = Detect2DConfig(backend="hf", min_score=0.0, nms_iou=0.5)
    table = detect(image_frame, cfg, state=det)
    assert table.num_rows == 2 * len(CAMS)  # the shifted car (IoU 0.9) is suppressed in each camera
    assert sorted(table.column("class_name").to_pylist()) == ["bus"] * 3 + ["car"] * 3
    assert min(table.column("score").to_pylist()) > 1 / (1 + np.exp(-1.5)) - 1e-6
    no_nms = detect(image_frame, cfg.model_copy(update={"nms_iou": 1.0}), state=det)
    assert no_nms.num_rows == 3 * len(CAMS)


def test_grounding_dino_tokens_map_to_classes(tiny_models, image_frame):
    classes = ("car", "truck", "traffic_cone")
    det = HFDetector(HFConfig(model_path=str(tiny_models["grounding-dino"]), box_threshold=0.3, text_threshold=0.25,
                              prompt_templates=["unused {name}"]), classes)
    assert det.caption.text == "a car. a truck. a traffic cone."
    tok = det.processor.tokenizer
    ids = tok(det.caption.text).input_ids
    pos = {w: ids.index(tok.convert_tokens_to_ids(w)) for w in ("truck", "traffic", "cone", "a")}
    logits = np.full((3, 64), -10.0)
    logits[:, len(ids):] = -np.inf  # beyond the caption, as the model masks it
    logits[0, pos["truck"]] = 3.0  # query 0: "truck"
    logits[1, [pos["traffic"], pos["cone"]]] = 2.0  # query 1: both tokens of "traffic cone"
    logits[2, pos["a"]] = 5.0  # query 2: only the article, which belongs to no class name
    boxes = [[0.5, 0.5, 0.5, 0.5], [0.25, 0.75, 0.1, 0.2], [0.5, 0.5, 1.0, 1.0]]
    det.model = CannedModel(logits, boxes)
    dets = det.detect(image_frame).select(np.array([c == "CAM_FRONT" for c in det.detect(image_frame).cameras]))
    order = np.argsort(dets.scores)
    assert list(dets.class_names[order]) == ["traffic_cone", "truck"]
    np.testing.assert_allclose(dets.boxes[order], [[32, 58.5, 48, 76.5], [40, 22.5, 120, 67.5]], atol=1e-3)
    np.testing.assert_allclose(dets.scores[order], 1 / (1 + np.exp(-np.array([2.0, 3.0]))), atol=1e-6)


# ------------------------------------------------------------------------------------- errors


def test_missing_model_path_says_how_to_get_weights(image_frame):
    with pytest.raises(ConfigError, match="detect2d.hf.model_path") as err:
        detect(image_frame, Detect2DConfig(backend="hf"))
    assert "--local-dir" in str(err.value)


def test_model_type_is_read_from_config_json(tiny_models, tmp_path):
    cfg = HFConfig(model_path=str(tiny_models["owlvit"]), model_type="owlv2")
    with pytest.raises(ConfigError, match="holds a 'owlvit' model"):
        HFDetector(cfg, ("car",))
    bad = tmp_path / "not_a_detector"
    shutil.copytree(tiny_models["owlv2"], bad)
    (bad / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(ConfigError, match="not a supported"):
        HFDetector(HFConfig(model_path=str(bad)), ("car",))
    with pytest.raises(ConfigError, match="no config.json"):
        HFDetector(HFConfig(model_path=str(tmp_path)), ("car",))


def test_image_errors_name_the_file(tiny_models, image_frame, tmp_path):
    cfg = hf_cfg(tiny_models["owlvit"])
    cam = image_frame.cameras[1]
    missing = frame(cameras=(camera("CAM_FRONT", width=W, height=H, image_path=str(tmp_path / "nope.png")),))
    with pytest.raises(DataError, match="image not found") as err:
        detect(missing, cfg)
    assert "nope.png" in str(err.value)
    (tmp_path / "junk.png").write_bytes(b"not an image")
    junk = frame(cameras=(camera("CAM_FRONT", width=W, height=H, image_path=str(tmp_path / "junk.png")),))
    with pytest.raises(DataError, match="unreadable"):
        detect(junk, cfg)
    resized = frame(cameras=(camera("CAM_FRONT", width=2 * W, height=2 * H, image_path=cam.image_path),))
    with pytest.raises(DataError, match="calibrated for 320x180"):
        detect(resized, cfg)


def test_overlong_prompt_is_refused_not_truncated(tiny_models):
    long_template = "a blurry distant photo of a {name} on the road"  # > 32 byte tokens
    with pytest.raises(ConfigError, match="detect2d.hf.prompt_templates"):
        HFDetector(HFConfig(model_path=str(tiny_models["owlv2"]), prompt_templates=[long_template]), ("construction_vehicle",))


def test_bad_template_and_unknown_prompt_name(tiny_models):
    from labelfactory.errors import UnknownClassError

    with pytest.raises(ConfigError, match=r"\{name\}"):
        HFDetector(HFConfig(model_path=str(tiny_models["owlv2"]), prompt_templates=["a photo"]), ("car",))
    with pytest.raises(UnknownClassError, match="'pedestrians'"):
        HFDetector(HFConfig(model_path=str(tiny_models["owlv2"]), prompt_names={"pedestrians": "person"}), ("car",))


def test_prompt_names_override_humanised_names(tiny_models):
    det = HFDetector(HFConfig(model_path=str(tiny_models["grounding-dino"]), prompt_names={"pedestrian": "person"}),
                     ("pedestrian", "traffic_cone"))
    assert det.caption.text == "a person. a traffic cone."


def test_metadata_names_the_model(tiny_models):
    meta = detector_metadata(hf_cfg(tiny_models["grounding-dino"]))
    assert meta["detector"] == "hf:grounding-dino" and meta["simulated"] == "false"
    assert meta["model_version"].startswith("grounding-dino@") and meta["transformers_version"]

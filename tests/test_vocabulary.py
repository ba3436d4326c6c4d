"""Class vocabularies: the records, the registry, selection by config, the errors, and what carries one.

``nuscenes`` is exactly the constants the nuScenes-only code reads; ``kitti`` names KITTI's types;
a config table makes a user's own. A split, a model and its artifact, the heatmap rows and the KITTI
adapter all carry their vocabulary, and each mismatch is an error naming it.
"""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.classes import (
    CLASS_INDEX, CLASSES, COMMON_SIZE_PRIORS, HALF_TURN_SYMMETRIC, HEADINGLESS, KITTI, NUSCENES, SPLITS, VOCABULARIES,
    Split, Vocabulary, get_split, get_vocabulary,
)
from labelfactory.config import load_config
from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.errors import ConfigError, SchemaError, StageError, UnknownClassError
from labelfactory.schemas.codecs import heatmap_proposals_from_table, heatmap_proposals_table
from tests.conftest import REPO

KITTI_ROOT = REPO / "tests" / "fixtures" / "real" / "kitti"
USER_TABLE = {"name": "rig", "classes": ["robot", "cart"], "size_priors": {"robot": [0.8, 0.6, 1.2], "cart": [1.5, 0.9, 1.0]},
              "headingless": ["cart"]}


def test_nuscenes_is_the_default_and_exactly_the_nuscenes_constants():
    assert get_vocabulary() is NUSCENES and VOCABULARIES["nuscenes"] is NUSCENES
    assert NUSCENES.classes == CLASSES and dict(NUSCENES.index) == CLASS_INDEX
    assert NUSCENES.size_priors == COMMON_SIZE_PRIORS
    assert NUSCENES.half_turn == HALF_TURN_SYMMETRIC and NUSCENES.headingless == HEADINGLESS
    assert NUSCENES.heading("barrier") == "half_turn" and NUSCENES.heading("traffic_cone") == "none"
    assert NUSCENES.heading("car") == "full" and NUSCENES.has_heading("barrier") and not NUSCENES.has_direction("barrier")
    assert SPLITS == {"novel4": NUSCENES.split("novel4"), "novel7": NUSCENES.split("novel7")}
    assert get_split("novel4") == SPLITS["novel4"] and SPLITS["novel4"].vocabulary is NUSCENES
    assert Split("x", ("car",), ("bus",)).vocabulary is NUSCENES  # a split without one is nuScenes'


def test_kitti_vocabulary():
    assert get_vocabulary("kitti") is KITTI
    assert KITTI.classes == ("Car", "Pedestrian", "Cyclist", "Van", "Truck")
    assert all(KITTI.heading(c) == "full" for c in KITTI.classes)
    assert set(KITTI.size_priors) == set(KITTI.classes) and all(min(p) > 0 for p in KITTI.priors)
    split = KITTI.split("custom", seen=["Car", "Pedestrian"])
    assert split.unseen == ("Cyclist", "Van", "Truck") and split.classes == KITTI.classes
    with pytest.raises(UnknownClassError, match="no split 'novel4' .*belongs to vocabulary 'nuscenes'"):
        KITTI.split("novel4")
    with pytest.raises(UnknownClassError, match="unknown class 'car' \\(vocabulary 'kitti'\\)"):
        KITTI.split("custom", seen=["car"])


def test_user_vocabulary_from_a_table_round_trips():
    vocab = get_vocabulary(USER_TABLE)
    assert vocab.name == "rig" and vocab.classes == ("robot", "cart") and vocab.heading("cart") == "none"
    assert Vocabulary.from_table(vocab.to_table()) == vocab
    assert Vocabulary.from_table(KITTI.to_table()) is KITTI  # a registered vocabulary's table is that vocabulary
    with pytest.raises(UnknownClassError, match="may not take the registered name 'kitti'"):
        get_vocabulary({**USER_TABLE, "name": "kitti"})
    with pytest.raises(UnknownClassError, match="size_priors must name exactly"):
        get_vocabulary({**USER_TABLE, "size_priors": {"robot": [1, 1, 1]}})
    with pytest.raises(UnknownClassError, match="listed twice"):
        Vocabulary("d", ("a", "a"), ((1, 1, 1), (1, 1, 1)))
    with pytest.raises(UnknownClassError, match="three positive metres"):
        Vocabulary("d", ("a",), ((1, 0, 1),))
    with pytest.raises(UnknownClassError, match="unknown class 'b'"):
        Vocabulary("d", ("a",), ((1, 1, 1),), headingless=frozenset({"b"}))
    with pytest.raises(UnknownClassError, match="unknown vocabulary 'coco'"):
        get_vocabulary("coco")


def test_config_selects_the_vocabulary():
    default = load_config()
    assert default.classes.vocabulary_obj() is NUSCENES and default.classes.split_obj() == SPLITS["novel4"]
    assert "vocabulary" not in default.classes.hash_view()  # the default leaves cache keys as they were
    kitti = load_config(overrides=['classes.vocabulary="kitti"', 'classes.unseen=["Van", "Truck"]'])
    split = kitti.classes.split_obj()
    assert split.vocabulary is KITTI and split.seen == ("Car", "Pedestrian", "Cyclist")
    assert kitti.classes.hash_view()["vocabulary"] == "kitti"
    own = load_config(overrides=[f"classes.vocabulary={{name = 'rig', classes = ['robot', 'cart'], size_priors = "
                                 "{robot = [0.8, 0.6, 1.2], cart = [1.5, 0.9, 1.0]}}", 'classes.seen=["robot"]'])
    assert own.classes.split_obj().unseen == ("cart",) and own.classes.vocabulary_obj().name == "rig"
    with pytest.raises(UnknownClassError, match="vocabulary 'kitti' has no split 'novel4'"):
        load_config(overrides=['classes.vocabulary="kitti"'])
    with pytest.raises(UnknownClassError, match="unknown class 'car' \\(vocabulary 'kitti'\\)"):
        load_config(overrides=['classes.vocabulary="kitti"', 'classes.seen=["car"]'])
    with pytest.raises(ConfigError, match="classes.vocabulary"):
        load_config(overrides=["classes.vocabulary={classes = ['a']}"])  # no size_priors


def test_heatmap_rows_carry_the_vocabulary_width():
    probs = np.random.default_rng(0).random((3, len(KITTI.classes))).astype(np.float32)
    tbl = heatmap_proposals_table("f0", np.zeros((3, 2)), probs, probs.argmax(1), probs.max(1), KITTI.classes)
    assert tbl.column("probs").to_pylist()[0] == pytest.approx(probs[0].tolist())
    back = heatmap_proposals_from_table(tbl, classes=KITTI.classes)
    assert np.array_equal(back["probs"], probs) and back["labels"].tolist() == probs.argmax(1).tolist()
    with pytest.raises(SchemaError, match="another vocabulary"):
        heatmap_proposals_from_table(tbl)  # read as nuScenes': names and widths do not fit


def test_kitti_adapter_maps_into_the_vocabulary():
    cfg = DatasetConfig(kind="kitti", root=str(KITTI_ROOT))
    nus, kit = make_adapter(cfg), make_adapter(cfg, KITTI)
    frame = nus.list_frames()[0]
    assert set(nus.load(frame).gt.classes) <= set(CLASSES)
    assert set(kit.load(frame).gt.classes) <= set(KITTI.classes) and len(kit.load(frame).gt) == len(nus.load(frame).gt)
    assert {a["class_name"] for a in kit.annotations_2d(frame)} <= set(KITTI.classes)
    assert nus.fingerprint(frame) != kit.fingerprint(frame)  # the GT names are part of what load returns
    assert make_adapter(cfg, NUSCENES).fingerprint(frame) == nus.fingerprint(frame)
    with pytest.raises(UnknownClassError, match="no class for KITTI types"):
        make_adapter(cfg, get_vocabulary(USER_TABLE))


def test_a_kind_without_a_vocabulary_mapping_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="maps its categories into the nuscenes vocabulary only"):
        make_adapter(DatasetConfig(kind="synthetic", root=str(tmp_path)), KITTI)


def test_a_model_records_its_vocabulary_and_loading_checks_it(tmp_path):
    from labelfactory.models import TeacherConfig
    from labelfactory.models.checkpoint import build_model, load_artifact, load_model, save_artifact

    cfg = TeacherConfig.tiny(lidar=True).with_unseen(["Van", "Truck"], KITTI)
    assert cfg.vocabulary is KITTI and cfg.num_classes == 5 and cfg.class_weights()[3] == cfg.unseen_cls_weight
    assert "vocabulary" not in cfg.model_dump()  # not a field: nuScenes configs (and their hashes) stay as they were
    model = build_model(cfg)
    assert model.cls_head[-1].out_features == 5
    save_artifact(tmp_path, model, {})
    assert load_model(tmp_path / "model.pt").cfg.vocabulary == KITTI
    assert load_artifact({"teacher": tmp_path}, "teacher", "teacher", KITTI).cfg.num_classes == 5
    with pytest.raises(StageError, match="trained over vocabulary"):
        load_artifact({"teacher": tmp_path}, "teacher", "teacher", NUSCENES)
    with pytest.raises(UnknownClassError, match="unseen_classes"):
        TeacherConfig.tiny().with_unseen(["Van"])  # not a nuScenes class


def test_the_nuscenes_evaluation_refuses_another_vocabulary():
    from labelfactory.eval.run import eval_stage

    cfg = load_config(overrides=['classes.vocabulary="kitti"', 'classes.unseen=["Cyclist"]'])
    with pytest.raises(ConfigError, match="nuScenes evaluation scores the nuscenes vocabulary"):
        eval_stage(cfg, "fuse")


def test_imported_detections_resolve_into_the_run_vocabulary():
    from labelfactory.detectors.file import FileConfig, load_index, metadata

    example = REPO / "configs" / "examples" / "kitti"
    to_kitti = {"car": "Car", "person": "Pedestrian", "bicycle": "Cyclist", "truck": "Truck", "train": "", "misc": ""}
    cfg = FileConfig(path=str(example / "coco_detections.json"), format="coco", image_map=str(example / "image_map.json"),
                     class_map=to_kitti)
    index = load_index(cfg, KITTI)
    names = {c for cams in index.groups.values() for d in cams.values() for c in d.class_names}
    assert names and names <= set(KITTI.classes)
    with pytest.raises(UnknownClassError, match="class_map maps 'car' to unknown class 'Car'"):
        load_index(cfg)  # the nuScenes vocabulary has no 'Car'
    assert metadata(cfg)["detections_sha256"] == index.digest  # the file's metadata needs no vocabulary


def test_prompt_names_are_classes_of_the_run_vocabulary():
    from labelfactory.detectors.prompts import QuerySet

    q = QuerySet.build(("Car", "Pedestrian"), ["a photo of a {name}"], {"Pedestrian": "person"}, KITTI)
    assert q.queries == ("a photo of a Car", "a photo of a person")
    with pytest.raises(UnknownClassError, match="detect2d.hf.prompt_names"):
        QuerySet.build(("Car",), ["a {name}"], {"pedestrian": "person"}, KITTI)

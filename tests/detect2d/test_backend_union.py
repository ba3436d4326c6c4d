"""``[detect2d]`` is a union of one section per registered backend, discriminated by ``backend``:
each backend brings its own table (and ``nms_iou`` default), another backend's table or a key that
moved into the hf table is refused naming the fix, cache keys are what they were before the
union, and a backend registered from a plugin module is a full member (config, stage, reference)."""

from __future__ import annotations

import pickle
import tomllib

import pytest

from labelfactory.config import config_from_dict, config_to_dict, load_config, stage_config_hash, write_config
from labelfactory.config_reference import config_reference
from labelfactory.detectors.registry import PLUGIN_ENV, backends
from labelfactory.errors import ConfigError
from labelfactory.stages.detect2d import STAGE, Detect2DConfig
from tests.detect2d.helpers import camera, detect, frame

#: ``stage_config_hash`` of detect2d at 066224f (the flat section before the union), per config.
HASHES_BEFORE_THE_UNION = {
    "default": "7a66c62b2488910e82d0ab0b4df87fa6e3f8eef61e5af5cf622f849be0c17f20",
    "hf": "def11af3d7d00dc8346d41647e737f521e72bdcf769d8921cb2a38710b516955",
    "hf_plain": "ff20cb741d85d517520f45852cb11180a2ffc41d0de226781a9763d19460798a",
    "file": "0e0b5f75355c2ffac29f7e528ba123250091c3bd442caa7fc093b232cbf1e4c8",
    "file_nms": "7287fc6cc9dec47060bcc0c1c8f118b982007143bf5694c4783327abff7d0614",
    "dataset": "400eb8738804982d01a7b439761a25faec72a147acf8359641f438d87367ba25",
    "simulated_knobs": "869b1815a250b6302e2289c992fbfd8e3ca01d7b822eab480c59fa8042093a9c",
}
#: the same configs as ``--set`` overrides; hf's prompt keys were ``detect2d.<key>`` then.
CONFIGS = {
    "default": [],
    "hf": ['detect2d.backend="hf"', 'detect2d.hf.model_path="models/owlv2"', "detect2d.hf.box_threshold=0.2",
           'detect2d.hf.prompt_templates=["a photo of a {name}", "a {name}"]',
           'detect2d.hf.prompt_names={pedestrian="person"}', 'detect2d.hf.caption_template="the {name}"'],
    "hf_plain": ['detect2d.backend="hf"', 'detect2d.hf.model_path="models/owlv2"'],
    "file": ['detect2d.backend="file"', 'detect2d.file.path="dets.json"', 'detect2d.file.format="coco"',
             'detect2d.file.image_map="map.json"', 'detect2d.file.class_map={person="pedestrian", train=""}',
             "detect2d.min_score=0.2"],
    "file_nms": ['detect2d.backend="file"', 'detect2d.file.path="dets"', "detect2d.nms_iou=0.3",
                 "detect2d.file.min_frame_fraction=0.2"],
    "dataset": ['detect2d.backend="dataset"'],
    "simulated_knobs": ["detect2d.simulated.seed=3", "detect2d.nms_iou=0.6"],
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_cache_keys_are_those_of_the_flat_section(name):
    cfg = load_config(None, CONFIGS[name])
    assert stage_config_hash(cfg, "detect2d", STAGE.uses) == HASHES_BEFORE_THE_UNION[name]


def test_each_backend_dumps_only_its_own_table_and_round_trips(tmp_path):
    for name, sets in CONFIGS.items():
        cfg = load_config(None, sets)
        dumped = config_to_dict(cfg)["detect2d"]
        assert set(dumped) - {"backend", "nms_iou", "min_score"} == ({cfg.detect2d.backend} & set(backends()) - {"dataset"})
        write_config(cfg, tmp_path / f"{name}.toml")
        again = load_config(tmp_path / f"{name}.toml")
        assert again.detect2d == cfg.detect2d and type(again.detect2d) is type(cfg.detect2d)
        assert pickle.loads(pickle.dumps(cfg.detect2d)) == cfg.detect2d


def test_the_nms_default_is_the_backends():
    assert load_config(None).detect2d.nms_iou == 0.5
    assert load_config(None, ['detect2d.backend="file"']).detect2d.nms_iou == 1.0
    assert load_config(None, ['detect2d.backend="dataset"']).detect2d.nms_iou == 0.5


@pytest.mark.parametrize("sets, names", [
    (['detect2d.backend="file"', 'detect2d.hf.model_path="m"'], ["detect2d.hf holds options of the 'hf' backend",
                                                                 "detect2d.backend is 'file'", 'detect2d.backend = "hf"',
                                                                 "remove the detect2d.hf table"]),
    (['detect2d.simulated.seed=1', 'detect2d.backend="dataset"'], ["detect2d.simulated holds options", "'dataset'"]),
    (['detect2d.file.path="d.json"'], ["detect2d.file holds options", "detect2d.backend is 'simulated'"]),
])
def test_another_backends_table_is_refused_naming_the_fix(sets, names):
    with pytest.raises(ConfigError) as err:
        load_config(None, sets)
    for text in names:
        assert text in str(err.value)


@pytest.mark.parametrize("key", ["prompt_templates", "caption_template", "prompt_names"])
def test_the_old_top_level_prompt_keys_name_their_new_place(key):
    value = {"prompt_templates": '["a {name}"]', "caption_template": '"a {name}"', "prompt_names": "{car = \"auto\"}"}[key]
    for backend in ("hf", "simulated"):
        with pytest.raises(ConfigError, match=f"detect2d.{key} is now detect2d.hf.{key}"):
            load_config(None, [f'detect2d.backend="{backend}"', f"detect2d.{key}={value}"])
    assert load_config(None, ['detect2d.backend="hf"', f"detect2d.hf.{key}={value}"]).detect2d.hf


def test_an_unknown_backend_lists_the_registered_ones():
    with pytest.raises(ConfigError, match="detect2d.backend 'yolo' is not a registered backend: use 'dataset', 'file'"):
        load_config(None, ['detect2d.backend="yolo"'])


def test_the_reference_prints_every_backends_keys_and_parses_back():
    text = config_reference(load_config(None))
    assert load_config(None).detect2d == config_from_dict(tomllib.loads(text)).detect2d
    lines = text.splitlines()
    assert "[detect2d.simulated]" in lines
    for name, spec in backends().items():
        if spec.config_type is None or name == "simulated":
            continue
        at = lines.index(f"# [detect2d.{name}]")
        assert f'# with detect2d.backend = "{name}"' in lines[at - 2]
        for key in spec.config_type.model_fields:
            assert any(ln.startswith(f"# {key} = ") for ln in lines[at:]), f"detect2d.{name}.{key}"


@pytest.fixture
def constant_backend(monkeypatch):
    monkeypatch.setenv(PLUGIN_ENV, "tests.detect2d.plugin_backend")
    yield backends()["constant"]


def test_a_plugin_backend_is_one_module(constant_backend, monkeypatch):
    cfg = load_config(None, ['detect2d.backend="constant"', 'detect2d.constant.class_name="bus"'])
    assert cfg.detect2d.nms_iou == 0.7 and cfg.detect2d.constant.class_name == "bus"
    assert "[detect2d.constant]" in config_reference(cfg).splitlines()
    assert "# [detect2d.constant]" in config_reference(load_config(None)).splitlines()
    fr = frame(cameras=(camera("CAM_FRONT"), camera("CAM_BACK", yaw=3.14)))
    table = detect(fr, cfg.detect2d)
    assert table.column("class_name").to_pylist() == ["bus", "bus"]
    assert set(table.column("detector").to_pylist()) == {"constant"}
    with pytest.raises(ConfigError, match="detect2d.constant holds options"):
        load_config(None, ['detect2d.constant.score=0.5'])
    monkeypatch.delenv(PLUGIN_ENV)
    assert "constant" not in backends()
    with pytest.raises(ConfigError, match="'constant' is not a registered backend"):
        load_config(None, ['detect2d.backend="constant"'])


def test_a_plugin_that_cannot_be_imported_is_a_config_error(monkeypatch):
    monkeypatch.setenv(PLUGIN_ENV, "tests.detect2d.no_such_backend")
    with pytest.raises(ConfigError, match="cannot import detector plugin 'tests.detect2d.no_such_backend'"):
        backends()


def test_the_section_class_of_a_dict_is_the_backends():
    assert type(Detect2DConfig.model_validate({"backend": "file"})).model_fields["backend"].default == "file"
    assert Detect2DConfig.model_validate({"backend": "hf", "hf": {"prompt_names": {"car": "auto"}}}).hf.prompt_names == {
        "car": "auto"}


@pytest.mark.parametrize("backend", ["dataset", "file", "hf", "simulated"])
def test_every_key_of_every_backend_has_its_description(backend):
    from tests.test_config_reference import undocumented

    text = config_reference(load_config(None, [f'detect2d.backend="{backend}"']))
    assert f"[detect2d.{backend}]" in text.splitlines() or backend == "dataset"
    assert undocumented(text) == []

"""Extension by registration: detector backends and dataset kinds are found from their modules,
and the config sections follow the registry."""

from __future__ import annotations

import sys

import pydantic
import pytest

from labelfactory.data.adapters import AdapterKind, DatasetConfig, adapter_kinds
from labelfactory.detectors.file import FileConfig
from labelfactory.detectors.hf import HFConfig
from labelfactory.detectors.registry import Backend, backends
from labelfactory.detectors.section import section_type
from labelfactory.detectors.simulated import SimulatedConfig
from labelfactory.registry import collect
from labelfactory.stages.detect2d import Detect2DConfig, external_inputs


def test_every_backend_module_registers_and_the_section_follows():
    found = backends()
    assert sorted(found) == ["dataset", "file", "hf", "simulated"]
    assert {n: b.config_type for n, b in found.items()} == {"dataset": None, "file": FileConfig, "hf": HFConfig,
                                                              "simulated": SimulatedConfig}
    for name, b in found.items():
        section = section_type(name)
        assert issubclass(section, Detect2DConfig) and type(Detect2DConfig(backend=name)) is section
        assert section.model_fields["backend"].default == name
        assert (section.model_fields[name].annotation if name in section.model_fields else None) is b.config_type
        assert set(section.model_fields) - {"backend", "nms_iou", "min_score"} <= {name}  # no other backend's table
    with pytest.raises(pydantic.ValidationError, match="'dataset', 'file', 'hf' or 'simulated'"):
        Detect2DConfig(backend="yolo")


def test_external_inputs_come_from_the_backend():
    assert external_inputs(Detect2DConfig()) == []
    assert external_inputs(Detect2DConfig(backend="file", file=FileConfig(path="d.json", image_map="m.json"))) == \
        ["d.json", "m.json"]
    assert external_inputs(Detect2DConfig(backend="hf", hf=HFConfig(model_path="models/owl"))) == ["models/owl"]
    assert external_inputs(Detect2DConfig(backend="hf")) == []


def test_every_dataset_module_registers_a_kind_with_its_own_section():
    kinds = adapter_kinds()
    assert sorted(kinds) == ["folder", "kitti", "nuscenes", "nuscenes-info", "synthetic"]
    for kind, spec in kinds.items():
        cfg = DatasetConfig(kind=kind)
        assert type(cfg) is spec.config_type and cfg.kind == kind and spec.categories.dataset in (kind, "nuscenes")
    assert "synth" in DatasetConfig.model_validate({"kind": "synthetic"}).model_dump()
    with pytest.raises(pydantic.ValidationError, match="synth"):
        DatasetConfig(kind="kitti", synth={})


def test_collect_finds_records_and_refuses_a_key_twice(tmp_path, monkeypatch):
    pkg = tmp_path / "lf_plugins_probe"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from labelfactory.detectors.registry import Backend\n"
                              "BACKEND = Backend('probe', None, None)\n")
    (pkg / "b.py").write_text("BACKEND = 'not a record'\n")
    (pkg / "_private.py").write_text("raise RuntimeError('never imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        found = collect("lf_plugins_probe", "BACKEND", Backend, lambda b: b.name)
        assert list(found) == ["probe"] and isinstance(found["probe"], Backend)
        assert collect("lf_plugins_probe", "ADAPTER", AdapterKind, lambda k: k.kind) == {}
        (pkg / "c.py").write_text("from labelfactory.detectors.registry import Backend\n"
                                  "BACKEND = Backend('probe', None, None)\n")
        with pytest.raises(ValueError, match="'probe' is registered twice"):
            collect("lf_plugins_probe", "BACKEND", Backend, lambda b: b.name)
    finally:
        for name in [m for m in sys.modules if m.startswith("lf_plugins_probe")]:
            del sys.modules[name]

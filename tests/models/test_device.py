"""Device names and precision of the torch stages (:mod:`labelfactory.models.device`)."""

from __future__ import annotations

import pytest
import torch

from labelfactory.config import canonical_hash, load_config, stage_config_hash
from labelfactory.errors import ConfigError
from labelfactory.models import InputSpec, StudentConfig, build_model, collate, make_sample
from labelfactory.models.device import autocast, gpu_resources, resolve_device
from labelfactory.stages import all_stages
from tests.models.toy import toy_scene

TORCH_STAGES = ("teacher", "student", "refine", "teacher_heatmaps", "predict")
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")


def test_auto_and_cpu_resolve_without_a_gpu():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


@NO_CUDA
@pytest.mark.parametrize("name", ["cuda", "cuda:1"])
def test_cuda_without_a_gpu_is_a_config_error_naming_the_key(name):
    with pytest.raises(ConfigError, match="no CUDA GPU") as err:
        resolve_device(name, "teacher.device")
    assert err.value.where == "teacher.device" and "cpu" in err.value.fix


@pytest.mark.parametrize("name", ["gpu", "cuda:x", "", "CPU"])
def test_bad_device_names_fail_validation(name):
    with pytest.raises(ConfigError, match="bad device"):
        resolve_device(name, "refine.device")
    with pytest.raises(ConfigError, match="refine.device"):
        load_config(None, [f'refine.device="{name}"'])


@NO_CUDA
def test_a_stage_asking_for_cuda_fails_at_setup_naming_its_key(tmp_path):
    cfg = load_config(None, ['predict.device="cuda"'])
    with pytest.raises(ConfigError) as err:
        cfg.predict.torch_device("predict")
    assert err.value.where == "predict.device"


def test_default_device_and_precision_leave_the_cache_keys_as_they_were():
    default = load_config(None, [])
    for name in TORCH_STAGES:
        section = getattr(default, name)
        dumped = section.model_dump(mode="json")
        assert "device" not in dumped and "precision" not in dumped, name
        placed = load_config(None, [f'{name}.device="cpu"', f'{name}.precision="bf16"'])
        assert getattr(placed, name).model_dump(mode="json") == {**dumped, "device": "cpu", "precision": "bf16"}
        uses = all_stages()[name].uses
        assert stage_config_hash(placed, name, uses) != stage_config_hash(default, name, uses)
        assert canonical_hash(getattr(load_config(None, [f'{name}.device="auto"']), name).model_dump(mode="json")) == \
            canonical_hash(dumped)


def test_gpu_resources_unless_cpu():
    assert gpu_resources("cpu") == {}
    assert gpu_resources("auto") == gpu_resources("cuda:0") == {"GPU": 1}


def test_bf16_autocast_keeps_the_student_loss_within_tolerance():
    cfg = StudentConfig.tiny()
    model = build_model(cfg, 0)
    frame, boxes, names, _, points = toy_scene(0, frame_id="f0", n=4)
    batch = collate([make_sample(frame, InputSpec.for_student(cfg), boxes, names, points=points)])
    full, _ = model.training_loss(batch)
    with autocast(torch.device("cpu"), "bf16"):
        half, _ = model.training_loss(batch)
    assert torch.isfinite(half) and float(half.detach()) == pytest.approx(float(full.detach()), rel=0.05)
    with autocast(torch.device("cpu"), "fp32"):
        same, _ = model.training_loss(batch)
    assert float(same.detach()) == float(full.detach())

"""GPU-aware scheduling: resource-tagged stages run on ``--resources GPU=1`` workers when the
cluster has one, and anywhere when it has none; stages that use torch declare a resource."""

from __future__ import annotations

import ast
import dataclasses
from functools import lru_cache
from pathlib import Path

import pytest

from labelfactory.config import load_config
from labelfactory.runtime.executor import DaskExecutor
from labelfactory.runtime.runner import Runner
from tests.distributed import faults as fault_hooks
from tests.distributed.pipeline import MAP_STAGES, STAGES, assert_same_rows, closure, overrides

GPU_STAGE = MAP_STAGES[1]  # the first stage after ingest, tagged for these tests only


def _run_tagged(address: str, run_dir: Path, dataset: Path) -> None:
    """Run up to GPU_STAGE in this process with GPU_STAGE declaring ``{"GPU": 1}``."""
    stages = {**STAGES, GPU_STAGE: dataclasses.replace(STAGES[GPU_STAGE], resources={"GPU": 1})}
    executor = DaskExecutor(address=address, retries=1)
    runner = Runner(load_config(None, overrides(run_dir, dataset, shard_size=2)), stages=stages, executor=executor)
    try:
        runner.run(until=GPU_STAGE)
    finally:
        runner.close()


@pytest.mark.distributed
def test_gpu_worker_receives_the_resource_tagged_tasks(cluster, reference, frame_ids, tiny_dataset, tmp_path):
    c, faults = cluster
    c.add_worker(name="gpu0", resources="GPU=1")
    gpu_pid = c.workers["gpu0"].proc.pid
    faults.plan(GPU_STAGE, "slow", seconds=0.0)  # log which process runs each frame
    _run_tagged(c.address, tmp_path / "run", tiny_dataset)
    ran = faults.calls()
    assert sorted(f for _, f in ran) == sorted(frame_ids)
    assert {pid for pid, _ in ran} == {gpu_pid}, "every tagged task must run on the GPU worker"
    assert_same_rows(tmp_path / "run", reference, closure(GPU_STAGE))


@pytest.mark.distributed
def test_cpu_only_cluster_still_runs_resource_tagged_stages(cluster, reference, frame_ids, tiny_dataset, tmp_path):
    c, faults = cluster
    assert not any(info.get("resources") for info in c.client.scheduler_info()["workers"].values())
    faults.plan(GPU_STAGE, "slow", seconds=0.0)
    _run_tagged(c.address, tmp_path / "run", tiny_dataset)
    assert sorted(f for _, f in faults.calls()) == sorted(frame_ids)
    assert_same_rows(tmp_path / "run", reference, closure(GPU_STAGE))


# ---------------------------------------------------------------------- declarations
def _source(module: str) -> Path | None:
    """The file of a labelfactory module (None for other modules and for ``from m import name`` names)."""
    import labelfactory
    import labelfactory.schemas
    import labelfactory.stages

    parts = module.split(".")
    if parts[0] != "labelfactory":
        return None
    mapped = {"stages": labelfactory.stages, "schemas": labelfactory.schemas}  # package-dir mappings
    if len(parts) > 1 and parts[1] in mapped:
        base, rest = Path(mapped[parts[1]].__path__[0]), parts[2:]
    else:
        base, rest = Path(labelfactory.__path__[0]), parts[1:]
    path = base.joinpath(*rest)
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


@lru_cache(maxsize=None)
def _imports(module: str) -> frozenset[str]:
    """Absolute names of every module ``module`` imports anywhere in its source (lazy imports included)."""
    source = _source(module)
    if source is None:
        return frozenset()
    package = module if source.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            names.add(base)
            names |= {f"{base}.{a.name}" for a in node.names}
    return frozenset(names)


def uses_torch(module: str) -> bool:
    """Does ``module`` reach torch through labelfactory imports (a static, transitive scan)?"""
    seen, todo = set(), [module]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        for name in _imports(mod):
            if name == "torch" or name.startswith("torch."):
                return True
            if _source(name) is not None:
                todo.append(name)
    return False


def _module_of(stage: str) -> str:
    from labelfactory.stages import all_stages

    declared = all_stages()[stage]
    return (declared.run_frame or declared.run_scene or declared.fit).__module__


#: torch stages that declare no resource (strict xfails: remove a name once its stage declares
#: ``resources_for`` or ``resources={"GPU": 1}``).
UNDECLARED: set[str] = set()

#: The section under which a stage runs torch, where its default does not (detect2d's simulated
#: default has no model; its ``hf`` backend does).
TORCH_SECTIONS = {"detect2d": {"backend": "hf", "hf": {"device": "cuda"}}}


def _section(name: str, overrides: dict | None = None):
    return STAGES[name].config_type.model_validate(overrides if overrides is not None else TORCH_SECTIONS.get(name, {}))


def _declaration_cases():
    for name in STAGES:
        marks = []
        if name in UNDECLARED:
            marks.append(pytest.mark.xfail(strict=True, reason=f"stages/{name}.py uses torch but declares no resources"))
        yield pytest.param(name, marks=marks, id=name)


def test_scan_sees_torch_where_it_is():
    assert uses_torch("labelfactory.models.train")
    assert not uses_torch("labelfactory.geometry.boxes")


@pytest.mark.parametrize("name", list(_declaration_cases()))
def test_stages_that_use_torch_declare_a_resource(name):
    if name not in TORCH_SECTIONS and not uses_torch(_module_of(name)):  # backends load by registry: no static import
        pytest.skip(f"{name} does not use torch")
    assert STAGES[name].resources_of(_section(name)).get("GPU", 0) > 0, (
        f"{name} uses torch: declare resources_for=lambda cfg: gpu_resources(cfg.device)")


def test_resources_follow_the_device():
    """Only work that runs torch off the CPU asks for a GPU worker."""
    assert STAGES["detect2d"].resources_of(_section("detect2d", {})) == {}  # simulated: no model
    assert STAGES["detect2d"].resources_of(_section("detect2d", {"backend": "hf"})) == {}  # hf's default device is the CPU
    torch_stages = [n for n in STAGES if n != "detect2d" and uses_torch(_module_of(n))]
    assert {"teacher", "student", "refine", "teacher_heatmaps", "predict"} <= set(torch_stages)
    for name in torch_stages:
        assert STAGES[name].resources_of(_section(name, {"device": "cpu"})) == {}, name
        assert STAGES[name].resources_of(_section(name, {"device": "cuda:1"})) == {"GPU": 1}, name


FIT_GPU_STAGE = next((n for n in STAGES if STAGES[n].kind == "fit"), None)


@pytest.mark.distributed
@pytest.mark.skipif(FIT_GPU_STAGE is None, reason="no fit stage registered")
def test_resource_tagged_fit_stage_trains_on_the_gpu_worker(cluster, tiny_dataset, tmp_path):
    c, faults = cluster
    c.add_worker(name="gpu0", resources="GPU=1")
    gpu_pid = c.workers["gpu0"].proc.pid
    faults.plan(FIT_GPU_STAGE, "slow", seconds=0.0)
    stages = {**STAGES, FIT_GPU_STAGE: dataclasses.replace(STAGES[FIT_GPU_STAGE], resources={"GPU": 1})}
    runner = Runner(load_config(None, overrides(tmp_path / "run", tiny_dataset, shard_size=6)), stages=stages,
                    executor=DaskExecutor(address=c.address, retries=1))
    with fault_hooks.installed(faults.plan_path):  # the driver logs too, should the fit run here
        try:
            runner.run(until=FIT_GPU_STAGE)
        finally:
            runner.close()
    assert [pid for pid, frame in faults.calls() if frame == fault_hooks.FIT_CALL] == [gpu_pid]

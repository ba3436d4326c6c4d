"""The runner: plan what is missing or stale, run it in dependency order, record everything.

Planning is :class:`~labelfactory.runtime.planner.Planner` over the :class:`~labelfactory.runtime.dag.Dag`;
tasks run through an :class:`~labelfactory.runtime.executor.Executor`; every byte on disk goes
through the :class:`~labelfactory.store.run.RunStore`. The runner dispatches on stage *kind*
(sharded or fit), never on a stage's name.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import asdict, dataclass, field

from labelfactory.config import config_to_dict, config_toml
from labelfactory.errors import PartialRunError, StageError, error_text
from labelfactory.runtime.dag import Dag
from labelfactory.runtime.planner import Planner, Plans, ShardPlan
from labelfactory.runtime.progress import StageProgress
from labelfactory.runtime.stage import Stage
from labelfactory.runtime.tasks import ShardTask, execute_shard
from labelfactory.store.run import RunStore


@dataclass
class StageResult:
    stage: str
    total: int
    reused: int = 0
    computed: int = 0
    failed_shards: list[dict] = field(default_factory=list)
    failed_frames: int = 0
    seconds: float = 0.0


class Runner:
    """Plans and runs the stages of one run directory."""

    def __init__(self, config, stages: dict[str, Stage] | None = None, executor=None, console=None):
        from labelfactory.stages import all_stages

        self.config = config
        self.dag = Dag((stages or all_stages()).values())
        self.stages = self.dag.stages
        self.store = RunStore(config.run.dir)
        self.planner = Planner(config, self.dag, self.store)
        self.executor = executor
        self.progress = StageProgress(console=console)
        self._token = uuid.uuid4().hex
        self.current_stage: str | None = None  # the stage being planned or run (for interruption notes)
        self.results: list[StageResult] = []

    # ------------------------------------------------------------------ queries
    @property
    def run_dir(self):
        return self.store.root

    def stage_dir(self, name: str):
        return self.store.stage_dir(name)

    def downstream(self, name: str) -> list[str]:
        return self.dag.downstream(name)

    def upstream_closure(self, name: str) -> list[str]:
        return self.dag.upstream(name)

    def plan(self, stage_names: list[str] | None = None) -> Plans:
        """Plan every stage (in DAG order) as if upstream stages were already fresh where they are."""
        return self.planner.plan(stage_names)

    def failed_frames(self, stage: str) -> int:
        return self.store.failed_frames(stage)

    # ------------------------------------------------------------------ running
    def run(self, until: str | None = None, only: list[str] | None = None, force: list[str] | None = None) -> list[StageResult]:
        """Run stages in dependency order: all, up to ``until`` (inclusive), or ``only`` some."""
        force = list(force or [])
        self.dag.check([*force, *([until] if until else []), *(only or [])])
        targets = list(self.dag.order)
        if until:
            targets = self.dag.upstream(until)
        if only:
            targets = [n for n in self.dag.order if n in only]
        needed = {n for t in targets for n in self.dag.upstream(t)}
        results = self.results = []
        self.store.create(self.config.run.name)
        with self.store.lock():
            self.store.write_config(config_toml(self.config))
            plans: Plans = {}
            for name in self.dag.order:
                if name not in needed:
                    continue
                self.current_stage = name
                plans[name] = self.planner.plan_stage(name, plans)
                if name not in targets:
                    stale = sum(not p.fresh for p in plans[name])
                    if stale:
                        raise StageError(f"upstream stage {name} has {stale} stale or missing shard(s)",
                                         fix=f"run `labelfactory {name}` first, or `labelfactory run --until {targets[-1]}`")
                    continue
                if name in force:
                    for p in plans[name]:
                        p.fresh, p.reason = False, "forced"
                result = self._run_stage(self.stages[name], plans[name])
                results.append(result)
                plans[name] = self.planner.plan_stage(name, plans)
                try:
                    self.store.write_failures(list(self.dag.order))
                except OSError:
                    if not result.failed_shards:
                        raise
                if result.failed_shards:
                    first = result.failed_shards[0]
                    raise StageError(f"stage {name}: {len(result.failed_shards)} shard(s) failed; first: {first['message']}",
                                     where=f"{name}/{first['shard']}",
                                     fix=(first["fix"] + "; " if first["fix"] else "")
                                     + f"all failures are listed in {self.store.failures_path}")
                self.store.mark_success(name)
            self.store.clear_interrupted()
        failed = sum(self.failed_frames(r.stage) for r in results)
        if failed:
            raise PartialRunError(f"{failed} frame(s) failed and were skipped; the rest completed",
                                  where=self.store.failures_path,
                                  fix="fix the inputs named there and rerun: only affected shards are recomputed")
        return results

    def _executor(self):
        if self.executor is None:
            from labelfactory.runtime.executor import make_executor

            self.executor = make_executor(self.config.run.workers, self.config.run.scheduler, self.config.run.retries)
        return self.executor

    def _run_stage(self, stage: Stage, plans: list[ShardPlan]) -> StageResult:
        t0 = time.time()
        result = StageResult(stage.name, total=len(plans), reused=sum(p.fresh for p in plans))
        todo = [p for p in plans if not p.fresh]
        self.store.stage_dir(stage.name).mkdir(parents=True, exist_ok=True)
        self.store.remove_stale_temps(stage.name)
        blocked = [p for p in todo if p.key is None]
        if blocked:
            raise StageError(f"stage {stage.name}: shard {blocked[0].shard} of upstream stage(s) "
                             f"{', '.join(blocked[0].waiting)} changed or vanished while this run was in progress",
                             where=self.store.root,
                             fix="make sure no other process writes this run directory (e.g. orphaned cluster "
                                 "tasks of a killed run), then rerun")
        if stage.kind == "fit":
            if todo:
                self._run_fit(stage, todo[0])
                result.computed = 1
            self.store.prune_work(stage.name, plans[0].key)
        else:
            if todo:
                self._run_shards(stage, plans, todo, result)
            self.store.write_summary(stage.name, stage.version, self.planner.config_hash(stage), [p.shard for p in plans])
            self.store.prune(stage.name, [p.shard for p in plans])
        result.seconds = time.time() - t0
        self.progress.summary(result)
        return result

    def _run_shards(self, stage: Stage, plans: list[ShardPlan], todo: list[ShardPlan], result: StageResult) -> None:
        cfg_dict = config_to_dict(self.config)
        artifacts = {n: str(self.store.artifact_dir(n)) for n in stage.inputs if self.stages[n].kind == "fit"}
        from labelfactory.data.adapters import for_worker

        reads = stage.reads_adapter_of(getattr(self.config, stage.name, None))
        adapter = self.planner.adapter() if reads else None  # its index read once, here
        tasks = [ShardTask(str(self.store.root), stage.name, p.shard, p.frames, asdict(p.key), cfg_dict, p.upstream_files,
                           artifacts, self.config.run.on_error, p.excluded, self._token,
                           for_worker(adapter, p.frames) if adapter is not None else None) for p in todo]
        keys = [f"{stage.name}-{p.shard}-{p.key.config_hash[:8]}-{time.time_ns()}" for p in todo]
        executor = self._executor()
        with self.progress.stage(stage.name, len(plans), done=result.reused) as bar:
            for task, out in executor.run(execute_shard, tasks, keys, stage.resources_of(getattr(self.config, stage.name, None))):
                if isinstance(out, BaseException):
                    failure = {"shard": task.shard, "frame_id": getattr(out, "frame_id", ""),
                               "error": getattr(out, "error", "") or type(out).__name__,
                               "message": error_text(out), "fix": getattr(out, "fix", None) or ""}
                    result.failed_shards.append(failure)
                    try:
                        self.store.write_shard_failure(stage.name, task.shard, failure)
                    except OSError as exc:  # e.g. the disk that failed the task is still full
                        failure["message"] += f" (and its failure note could not be written: {exc.strerror})"
                    bar.advance(failed=True)
                    if self.config.run.on_error == "fail" and not executor.concurrent:
                        break
                    continue
                self.store.clear_shard_failure(stage.name, task.shard)
                result.computed += 1
                result.failed_frames += sum(f["error"] != "UpstreamFailed" for f in out["failed"])
                bar.advance()

    def _run_fit(self, stage: Stage, plan: ShardPlan) -> None:
        """Train in this process, or, when the stage declares resources that a cluster worker
        advertises (e.g. ``dask worker --resources GPU=1``), as one task on that worker."""
        from labelfactory.runtime.fit import FitTask, execute_fit, execute_fit_task

        executor = self._executor()
        resources = stage.resources_of(getattr(self.config, stage.name, None))
        if resources and executor.can_place(resources):
            task = FitTask(str(self.store.root), config_to_dict(self.config), stage.name, asdict(plan.key))
            key = f"{stage.name}-fit-{plan.key.config_hash[:8]}-{time.time_ns()}"
            for _, out in executor.run(execute_fit_task, [task], [key], resources):
                if isinstance(out, BaseException):
                    raise out
            return
        if resources and executor.concurrent and any(v > 1 for v in resources.values()):
            need = ", ".join(f"{k}={v}" for k, v in resources.items())
            self.progress.note(f"{stage.name}: no dask worker advertises {need}, so it trains in this process "
                               f"(with {stage.name}.ranks = R one worker runs every rank: start it with "
                               f"--resources GPU=R and DASK_DISTRIBUTED__WORKER__DAEMON=False)")
        execute_fit(self.store, self.stages, stage, self.config, plan.key)

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()

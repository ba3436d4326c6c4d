"""Freshness planning: for each stage, its tasks, their cache keys, and whether the stored output
is reusable.

A task's key is (stage version, canonical config hash, fingerprints of what it reads). The
fingerprint of an upstream sharded stage is the sha256 of the one shard covering the task's frames
(or a hash of the covering shards' sha256s when several do, e.g. a scene spanning two frame
groups); of a fit stage its artifact hash; of the dataset the adapter's per-frame fingerprints.
One planner per stage kind (:data:`PLANNERS`); the runner calls :meth:`Planner.plan_stage` and
never looks at stage names.

Readers (report, eval, viz, export) ask :func:`require_fresh` whether the stages they read are
fresh for the config they were given: the same plans, with the source stage judged by its records
(:meth:`Planner.plan_source_as_recorded`) so that no reader opens the dataset.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import pyarrow.parquet as pq

from labelfactory.config import canonical_hash, stage_config_hash
from labelfactory.data.checks import fingerprint_mode
from labelfactory.errors import LabelFactoryError, StageError
from labelfactory.runtime.dag import Dag
from labelfactory.runtime.stage import Stage
from labelfactory.store.manifest import ShardKey
from labelfactory.store.run import ARTIFACT, RunStore, scene_shard_name, shard_name


@dataclass
class ShardPlan:
    """One task of a stage: a shard (frame group or scene) or a fit stage's artifact."""

    shard: str
    frames: list[str]
    key: ShardKey | None  # None when an upstream input is not fresh yet
    fresh: bool
    reason: str = ""
    upstream_files: dict[str, list[str]] = field(default_factory=dict)
    excluded: list[dict] = field(default_factory=list)  # frames failed upstream: {frame_id, error, message}
    waiting: list[str] = field(default_factory=list)  # upstream stages not fresh for this task


Plans = dict[str, list[ShardPlan]]
#: A consequence, not a cause: the task waits on an upstream stage that is itself stale.
WAITING = "upstream not ready"
NOT_RUN = "not run"


@dataclass(frozen=True)
class Staleness:
    """Why stored output of ``stage`` is not what the current config would make: ``reason`` (a
    planner reason, e.g. ``config changed``, ``stage version changed``, ``inputs changed``,
    ``file changed on disk``, or :data:`NOT_RUN`), for ``tasks`` of the stage's ``total`` tasks
    (shards, or its artifact); ``made_with``: the config hashes (for ``stage version changed``:
    the versions) their records carry; ``current``: this config's hash (or the code's version)."""

    stage: str
    reason: str
    tasks: int
    total: int
    made_with: tuple[str, ...] = ()
    current: str = ""
    unit: str = "shard"

    def _made(self) -> str:
        return ", ".join(h[:8] for h in self.made_with) or "?"

    def describe(self) -> str:
        if self.reason == NOT_RUN:
            return f"stage {self.stage} has not run"
        what = f"{self.tasks} of {self.total} {self.stage} {self.unit}(s)" if self.unit == "shard" else f"the {self.stage} {self.unit}"
        if self.reason == "config changed":
            return f"{what} made with config {self._made()}, the current config is {self.current[:8]}"
        if self.reason == "stage version changed":
            return f"{what} made by stage version {self._made()}, the code is version {self.current}"
        if self.reason == "inputs changed":
            return f"{what} computed from other upstream output than the run holds now (inputs changed)"
        return f"{what}: {self.reason}"

    def warning(self) -> str:
        """The line a reader prints when told to read it anyway."""
        if self.reason == "config changed":
            return (f"reading {self.stage} {self.unit}s made with config {self._made()}, the current config is "
                    f"{self.current[:8]}")
        return f"reading {self.stage}, which is not fresh for this config: {self.describe()}"


class Planner:
    """Plans the stages of one run (reads the store and the dataset adapter, writes nothing)."""

    def __init__(self, config, dag: Dag, store: RunStore):
        self.config, self.dag, self.store = config, dag, store
        self._adapter = None
        self._external: dict[str, str] = {}
        self._scenes: tuple[tuple, dict[str, list[str]]] | None = None
        self._index: dict[str, tuple[list[ShardPlan], dict[str, int]]] = {}

    def adapter(self):
        if self._adapter is None:
            from labelfactory.data.adapters import make_adapter

            self._adapter = make_adapter(self.config.dataset, self.config.classes.vocabulary_obj())
        return self._adapter

    def config_hash(self, stage: Stage) -> str:
        return stage_config_hash(self.config, stage.name, stage.uses)

    def plan_stage(self, name: str, plans: Plans) -> list[ShardPlan]:
        stage = self.dag[name]
        return PLANNERS[stage.kind](self, stage, plans)

    def plan(self, names: list[str] | None = None) -> Plans:
        """Plan stages in DAG order (all, or ``names``), each as if its upstream were as it is now."""
        plans: Plans = {}
        for name in self.dag.order:
            if names is None or name in names:
                plans[name] = self.plan_stage(name, plans)
        return plans

    # ------------------------------------------------------------------ kinds
    def plan_source(self, stage: Stage, plans: Plans) -> list[ShardPlan]:
        adapter = self.adapter()
        frame_ids = list(adapter.list_frames())
        if self.config.dataset.max_frames:
            frame_ids = frame_ids[: self.config.dataset.max_frames]
        if len(set(frame_ids)) != len(frame_ids):
            seen: set[str] = set()
            dupes = sorted({f for f in frame_ids if f in seen or seen.add(f)})
            raise LabelFactoryError(f"duplicated frame ids {dupes[:5]}", where=self.config.dataset.root,
                                    fix="each frame id must be unique in the dataset")
        if not frame_ids:
            raise LabelFactoryError("dataset has no frames", where=self.config.dataset.root,
                                    fix="check dataset.root / dataset.version")
        size = max(1, self.config.run.shard_size)
        cfg_hash = self.config_hash(stage)
        out = []
        for i in range(0, len(frame_ids), size):
            frames = frame_ids[i : i + size]
            with fingerprint_mode(self.config.run.fingerprint):
                prints = [adapter.fingerprint(f) for f in frames]
            key = ShardKey(stage.version, cfg_hash, {"dataset": canonical_hash(prints)})
            name = shard_name(i // size)
            fresh, reason = self.store.shard_is_fresh(stage.name, name, key, frames)
            out.append(ShardPlan(name, frames, key, fresh, reason))
        return out

    def plan_map(self, stage: Stage, plans: Plans) -> list[ShardPlan]:
        """One task per source shard, over that shard's frames."""
        source = self.dag.source
        out = []
        for sp in plans[source]:
            rec = self.store.record(source, sp.shard) if sp.fresh else None
            if rec is None:
                out.append(ShardPlan(sp.shard, sp.frames, None, False, "upstream not ready", waiting=[source]))
            else:
                out.append(self._plan_task(stage, plans, sp.shard, rec.frames))
        return out

    def plan_scene(self, stage: Stage, plans: Plans) -> list[ShardPlan]:
        """One task per scene, over the scene's frames in time order (timestamp, then frame id)."""
        if not all(p.fresh for p in plans[self.dag.source]):
            return [ShardPlan("scenes", [], None, False, "upstream not ready", waiting=[self.dag.source])]
        return [self._plan_task(stage, plans, scene_shard_name(scene), frames) for scene, frames in self.scenes(plans).items()]

    def plan_fit(self, stage: Stage, plans: Plans) -> list[ShardPlan]:
        inputs: dict[str, str] = {}
        for name in stage.inputs:
            up = plans.get(name) or []
            if not up or not all(p.fresh for p in up):
                return [ShardPlan(ARTIFACT, [], None, False, "upstream not ready", waiting=[name])]
            if self.dag[name].kind == "fit":
                inputs[name] = self.store.artifact_fingerprint(name) or ""
            else:
                recs = self.store.records(name)
                inputs[name] = canonical_hash([recs[p.shard].sha256 for p in up])
        key = ShardKey(stage.version, self.config_hash(stage), inputs)
        fresh, reason = self.store.artifact_is_fresh(stage.name, key)
        return [ShardPlan(ARTIFACT, [], key, fresh, reason)]

    # ------------------------------------------------------------------ reading
    def plan_source_as_recorded(self, stage: Stage) -> list[ShardPlan]:
        """The source stage's recorded shards, each checked against this config's key with its
        recorded dataset fingerprint (so the dataset is never opened), plus its failed shards."""
        cfg_hash = self.config_hash(stage)
        out = []
        recs = self.store.records(stage.name)
        for name, rec in sorted(recs.items()):
            key = ShardKey(stage.version, cfg_hash, dict(rec.key.inputs))
            fresh, reason = self.store.shard_is_fresh(stage.name, name, key, rec.frames)
            out.append(ShardPlan(name, rec.frames, key, fresh, reason))
        out += [ShardPlan(f["shard"], [], None, False, "missing") for f in self.store.shard_failures(stage.name)
                if f["shard"] not in recs]
        return out

    def plan_for_reading(self, names: Iterable[str]) -> Plans:
        """Plans of ``names`` and every stage they need, as :meth:`plan` but with the source stage
        :meth:`plan_source_as_recorded`."""
        needed = {n for name in names for n in self.dag.upstream(name)}
        plans: Plans = {}
        for name in self.dag.order:
            if name in needed:
                plans[name] = (self.plan_source_as_recorded(self.dag[name]) if name == self.dag.source
                               else self.plan_stage(name, plans))
        return plans

    def stale_for_reading(self, names: Iterable[str]) -> list[Staleness]:
        """What of ``names`` and of the stages they were computed from is not fresh for this
        config, in DAG order (empty: all fresh). Tasks only waiting on a stale upstream stage are
        not listed: the upstream stage is."""
        out: list[Staleness] = []
        for name, plans in self.plan_for_reading(names).items():
            stage = self.dag[name]
            recs = self.store.records(name)
            if not recs:
                out.append(Staleness(name, NOT_RUN, len(plans), len(plans)))
                continue
            failed = {f["shard"] for f in self.store.shard_failures(name)}
            by_reason: dict[str, list[ShardPlan]] = {}
            for p in plans:
                if not p.fresh and p.reason != WAITING:
                    reason = f"failed ({self.store.failures_path.name} says why)" if p.shard in failed else p.reason
                    by_reason.setdefault(reason, []).append(p)
            for reason, stale in by_reason.items():
                made: tuple[str, ...] = ()
                current = ""
                if reason == "config changed":
                    made = tuple(sorted({recs[p.shard].key.config_hash for p in stale if p.shard in recs}))
                    current = self.config_hash(stage)
                elif reason == "stage version changed":
                    made = tuple(sorted({recs[p.shard].key.stage_version for p in stale if p.shard in recs}))
                    current = stage.version
                out.append(Staleness(name, reason, len(stale), len(plans), made, current,
                                     "shard" if stage.sharded else "artifact"))
        return out

    # ------------------------------------------------------------------ shared
    def scenes(self, plans: Plans) -> dict[str, list[str]]:
        """Scene id -> its frame ids in time order (timestamp, then id), from the source stage's
        shards. A frame that failed in the source stage has no row, so no scene of its own: it is
        listed last in the scene of the frame before it in the source order (adapters list frames
        scene by scene), so that scene's task records it as failed upstream instead of losing it."""
        source = self.dag.source
        recs = self.store.records(source)
        token = tuple((p.shard, recs[p.shard].sha256) for p in plans[source] if p.shard in recs)
        if self._scenes is None or self._scenes[0] != token:
            timed: dict[str, list[tuple[int, str]]] = {}
            order: list[tuple[str, str | None]] = []  # (frame, scene or None when it has no row)
            for p in plans[source]:
                rec = recs[p.shard]
                t = pq.read_table(self.store.stage_dir(source) / rec.file, columns=["frame_id", "scene_id", "timestamp"])
                scene_of = {}
                for scene, ts, frame in zip(t["scene_id"].to_pylist(), t["timestamp"].to_pylist(), t["frame_id"].to_pylist()):
                    scene_of[frame] = scene or frame
                    timed.setdefault(scene or frame, []).append((ts, frame))
                order += [(f, scene_of.get(f)) for f in rec.frames]
            scenes = {s: [f for _, f in sorted(v)] for s, v in timed.items()}
            known = [sc for _, sc in order if sc is not None]
            last = known[0] if known else None
            for frame, scene in order:
                if scene is not None:
                    last = scene
                elif last is not None:
                    scenes[last].append(frame)
            self._scenes = (token, scenes)
        return self._scenes[1]

    def _plan_task(self, stage: Stage, plans: Plans, shard: str, frames: list[str]) -> ShardPlan:
        """Plan one sharded task over ``frames``."""
        inputs: dict[str, str] = {}
        files: dict[str, list[str]] = {}
        excluded: dict[str, dict] = {}
        waiting: list[str] = []
        for name in self.dag.needs(stage.name):
            if self.dag[name].kind == "fit":
                fp = self.store.artifact_fingerprint(name) if plans.get(name) and plans[name][0].fresh else None
                if fp is None:
                    waiting.append(name)
                else:
                    inputs[name] = fp
                continue
            covering = self._covering(name, plans, frames)
            recs = [self.store.record(name, p.shard) if p.fresh else None for p in covering]
            if not covering or any(r is None for r in recs):
                waiting.append(name)
                continue
            if name in stage.inputs:
                inputs[name] = recs[0].sha256 if len(recs) == 1 else canonical_hash([[r.shard, r.sha256] for r in recs])
            files[name] = [str(self.store.stage_dir(name) / r.file) for r in recs]
            wanted = set(frames)
            for r in recs:
                for f in r.failed:
                    if f["frame_id"] in wanted:
                        excluded.setdefault(f["frame_id"], {"frame_id": f["frame_id"], "error": "UpstreamFailed",
                                                            "message": f"failed in {name}: {f['error']}"})
        if waiting:
            return ShardPlan(shard, frames, None, False, "upstream not ready", waiting=waiting)
        todo = [f for f in frames if f not in excluded]
        if stage.external_inputs is not None:
            inputs["external"] = self._external_fingerprint(stage)
        key = ShardKey(stage.version, self.config_hash(stage), inputs)
        fresh, reason = self.store.shard_is_fresh(stage.name, shard, key, todo)
        return ShardPlan(shard, todo, key, fresh, reason, files, list(excluded.values()))

    def _covering(self, name: str, plans: Plans, frames: list[str]) -> list[ShardPlan]:
        """The planned shards of upstream ``name`` that hold (or excluded) any of ``frames``, in order."""
        up = plans.get(name, [])
        cached = self._index.get(name)
        if cached is None or cached[0] is not up:
            index: dict[str, int] = {}
            for i, p in enumerate(up):
                for f in (*p.frames, *(e["frame_id"] for e in p.excluded)):
                    index.setdefault(f, i)
            cached = self._index[name] = (up, index)
        return [up[i] for i in sorted({cached[1][f] for f in frames if f in cached[1]})]

    def _external_fingerprint(self, stage: Stage) -> str:
        """Fingerprint of the files a stage's config points at (names, sizes, mtimes; once per planner)."""
        if stage.name not in self._external:
            entries = []
            for item in stage.external_inputs(getattr(self.config, stage.name)):
                path = Path(item)
                files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
                for f in files:
                    st = f.stat() if f.exists() else None
                    entries.append([str(f), st.st_size if st else -1, st.st_mtime_ns if st else -1])
            self._external[stage.name] = canonical_hash(entries)
        return self._external[stage.name]


PLANNERS: dict[str, Callable[[Planner, Stage, Plans], list[ShardPlan]]] = {
    "source": Planner.plan_source,
    "map": Planner.plan_map,
    "scene": Planner.plan_scene,
    "fit": Planner.plan_fit,
}


def require_fresh(config, stages: Iterable[str], allow_stale: bool = False) -> list[Staleness]:
    """Check that ``stages`` of the run of ``config`` (and everything they were computed from) are
    fresh for ``config`` before a reader reads them. A stage with no output at all, or with shards
    of several configs (:meth:`RunStore.refuse_mixed`), is a :class:`StageError` naming it.
    Otherwise stale output is a :class:`StageError` naming each stale stage, why, and the fix
    (``labelfactory run -c <config> --until <stage>``) — or, with ``allow_stale``, one ``warning:``
    line per stale stage on stderr. Returns what is stale."""
    from labelfactory.stages import all_stages

    stages = list(stages)
    dag = Dag(all_stages().values())
    store = RunStore(config.run.dir)
    dag.check(stages)
    for name in stages:
        if not store.records(name):
            raise StageError(f"stage {name} has no output in this run", where=store.stage_dir(name),
                             fix=f"run it first: labelfactory run -c <config> --until {name}")
        store.refuse_mixed(name)
    stale = Planner(config, dag, store).stale_for_reading(stages)
    if not stale:
        return stale
    if allow_stale:
        for s in stale:
            print(f"warning: {s.warning()}", file=sys.stderr, flush=True)
        return stale
    causes = {s.stage for s in stale}
    until = [n for n in dag.order if n in stages and causes & set(dag.upstream(n))][-1]
    affected = [n for n in dag.order if n in stages and (n in causes or causes & set(dag.upstream(n)))]
    what = f"stage {affected[0]} is" if len(affected) == 1 else f"stages {', '.join(affected)} are"
    raise StageError(f"{what} not fresh for this config: {'; '.join(s.describe() for s in stale)}",
                     where=store.stage_dir(stale[0].stage),
                     fix=f"bring it up to date: labelfactory run -c <config> --until {until} (or pass --allow-stale "
                         "to read it anyway, with a warning)")


"""The stage graph: dependency order from the stages' ``inputs``, and closures over it.

Every non-source stage also needs the source stage (the frame index), whether or not it names it:
its tasks are cut by the source's frames. The order is a topological sort with ties broken by
name, so it is the same on every machine whatever order the stages were registered in.
"""

from __future__ import annotations

import heapq
from typing import Iterable

from labelfactory.errors import StageError
from labelfactory.runtime.stage import Stage


class Dag:
    """An immutable view of registered stages in dependency order."""

    def __init__(self, stages: Iterable[Stage]):
        by_name: dict[str, Stage] = {}
        for st in stages:
            if st.name in by_name:
                raise StageError(f"two stages are named {st.name!r}", fix="give every stage a unique name")
            by_name[st.name] = st
        sources = [n for n, st in by_name.items() if st.kind == "source"]
        if len(sources) > 1:
            raise StageError(f"more than one source stage: {', '.join(sorted(sources))}",
                             fix="a run has exactly one source stage (the frame index)")
        self.source: str | None = sources[0] if sources else None
        self._needs = {n: self._requires(st, by_name) for n, st in by_name.items()}
        self.order: tuple[str, ...] = self._toposort()
        self.stages: dict[str, Stage] = {n: by_name[n] for n in self.order}

    def _requires(self, stage: Stage, by_name: dict[str, Stage]) -> tuple[str, ...]:
        for inp in stage.inputs:
            if inp not in by_name:
                raise StageError(f"stage {stage.name} reads {inp!r}, which is not a registered stage",
                                 fix="register the upstream stage (a module under stages/) or fix the name")
        implicit = (self.source,) if self.source and stage.kind != "source" and self.source not in stage.inputs else ()
        return tuple(dict.fromkeys((*implicit, *stage.inputs)))

    def _toposort(self) -> tuple[str, ...]:
        indegree = {n: len(req) for n, req in self._needs.items()}
        users: dict[str, list[str]] = {n: [] for n in self._needs}
        for n, req in self._needs.items():
            for r in req:
                users[r].append(n)
        ready = [n for n, d in indegree.items() if d == 0]
        heapq.heapify(ready)
        order: list[str] = []
        while ready:
            n = heapq.heappop(ready)
            order.append(n)
            for u in users[n]:
                indegree[u] -= 1
                if indegree[u] == 0:
                    heapq.heappush(ready, u)
        if len(order) != len(self._needs):
            cyclic = sorted(n for n, d in indegree.items() if d > 0)
            raise StageError(f"the stages' inputs form a cycle through {', '.join(cyclic)}",
                             fix="a stage may only read stages that do not read it back")
        return tuple(order)

    def __contains__(self, name: str) -> bool:
        return name in self.stages

    def __getitem__(self, name: str) -> Stage:
        return self.stages[name]

    def needs(self, name: str) -> tuple[str, ...]:
        """The stages ``name`` reads directly (its inputs, plus the source stage)."""
        return self._needs[name]

    def upstream(self, name: str) -> list[str]:
        """``name`` and every stage it needs, in DAG order."""
        need, frontier = {name}, [name]
        while frontier:
            for r in self._needs[frontier.pop()]:
                if r not in need:
                    need.add(r)
                    frontier.append(r)
        return [n for n in self.order if n in need]

    def downstream(self, name: str) -> list[str]:
        """Every stage that needs ``name`` directly or transitively, in DAG order (``name`` excluded)."""
        out: set[str] = set()
        for n in self.order:
            if name in self._needs[n] or out & set(self._needs[n]):
                out.add(n)
        return [n for n in self.order if n in out]

    def check(self, names: Iterable[str]) -> None:
        """A usage error for any name that is not a stage."""
        from labelfactory.errors import ConfigError

        for name in names:
            if name not in self.stages:
                raise ConfigError(f"unknown stage {name!r}", where="--until/--force/stage",
                                  fix=f"use one of: {', '.join(self.order)}")

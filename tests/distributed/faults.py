"""Fault injection into stage code, driven by a JSON plan file.

Loaded into ``dask worker`` processes with ``--preload <this file>`` (dask then calls
:func:`dask_setup`), or into the test process with :func:`installed`. :func:`install` wraps the
``run_frame`` of every registered source/map stage, ``run_scene`` of every scene stage (once per
frame of the scene) and ``fit`` of every fit stage (logged as frame ``"<fit>"``); before each frame the wrapper reads the plan at
``$LF_FAULT_PLAN`` (missing file or env var: no fault, the stage runs unchanged)::

    {"stage": "gbs", "frame": "<frame id>" | null, "action": "raise" | "data-error" | "hang" | "slow",
     "seconds": 0.3, "dir": "<folder for markers>"}

* ``raise``: ``ValueError("injected fault ...")`` for ``frame``, on every attempt (a stage bug);
* ``data-error``: :class:`~labelfactory.errors.DataError` for ``frame`` (bad input: deterministic);
* ``hang``: the first process to reach ``frame`` claims ``<dir>/hang.claim``, writes its pid to
  ``<dir>/hang.pid`` and sleeps ``seconds`` (the test kills it meanwhile); later attempts, on any
  process, run normally;
* ``slow``: sleep ``seconds`` before every frame of ``stage`` (keeps a stage busy long enough to be
  interrupted).

Every call of a planned stage appends ``"<pid> <frame id>"`` to ``<dir>/calls.log`` (one short
``O_APPEND`` write, atomic across processes), so tests can count attempts per frame.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

PLAN_ENV = "LF_FAULT_PLAN"
FIT_CALL = "<fit>"  # the frame id logged for a call of a fit stage's ``fit``
_WRAPPED = "_lf_fault_original"


def read_plan() -> dict | None:
    path = os.environ.get(PLAN_ENV)
    if not path:
        return None
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None


def write_plan(path: Path, stage: str, action: str, frame: str | None = None, seconds: float = 0.0,
               marker_dir: Path | None = None) -> Path:
    """Write a plan atomically (workers read it concurrently); returns ``path``."""
    marker_dir = Path(marker_dir or path.parent)
    marker_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({"stage": stage, "frame": frame, "action": action, "seconds": seconds,
                               "dir": str(marker_dir)}))
    os.replace(tmp, path)
    return path


def calls(marker_dir: Path) -> list[tuple[int, str]]:
    """``(pid, frame id)`` of every call of the planned stage so far."""
    log = Path(marker_dir) / "calls.log"
    if not log.exists():
        return []
    return [(int(p), f) for p, f in (line.split(" ", 1) for line in log.read_text().splitlines() if line)]


@dataclass
class Faults:
    """A test's handle on its plan file and markers (the plan is read by every hooked process)."""

    plan_path: Path
    marker_dir: Path

    def plan(self, stage: str, action: str, frame: str | None = None, seconds: float = 0.0) -> None:
        write_plan(self.plan_path, stage, action, frame, seconds, self.marker_dir)

    def clear(self) -> None:
        self.plan_path.unlink(missing_ok=True)

    def calls(self) -> list[tuple[int, str]]:
        return calls(self.marker_dir)

    def hang_pid(self) -> int | None:
        try:
            return int((self.marker_dir / "hang.pid").read_text())
        except (FileNotFoundError, ValueError):
            return None


def _apply(plan: dict, stage: str, frame_id: str) -> None:
    if plan.get("stage") != stage:
        return
    marker_dir = Path(plan["dir"])
    fd = os.open(marker_dir / "calls.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, f"{os.getpid()} {frame_id}\n".encode())
    finally:
        os.close(fd)
    action, seconds = plan.get("action"), float(plan.get("seconds") or 0.0)
    if action == "slow":
        time.sleep(seconds)
        return
    if frame_id != plan.get("frame"):
        return
    if action == "raise":
        raise ValueError(f"injected fault on frame {frame_id}")
    if action == "data-error":
        from labelfactory.errors import DataError

        raise DataError("injected bad input", where=f"frame {frame_id}", fix="replace the injected file")
    if action == "hang":
        try:
            os.close(os.open(marker_dir / "hang.claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return  # a retry after the hanging process was killed: run normally
        tmp = marker_dir / f".hang.pid.{os.getpid()}"
        tmp.write_text(str(os.getpid()))
        os.replace(tmp, marker_dir / "hang.pid")
        time.sleep(seconds)


def _wrap(stage):
    if stage.kind == "fit":
        original_fit = stage.fit

        def fit(ctx):
            plan = read_plan()
            if plan is not None:
                _apply(plan, stage.name, FIT_CALL)
            return original_fit(ctx)

        return dataclasses.replace(stage, fit=fit)
    if stage.kind == "scene":
        original_scene = stage.run_scene

        def run_scene(ctx):
            plan = read_plan()
            if plan is not None:
                for fr in ctx.frames:
                    _apply(plan, stage.name, fr.frame_id)
            return original_scene(ctx)

        return dataclasses.replace(stage, run_scene=run_scene)
    original = stage.run_frame

    def run_frame(ctx):
        plan = read_plan()
        if plan is not None:
            _apply(plan, stage.name, ctx.frame_id)
        return original(ctx)

    return dataclasses.replace(stage, run_frame=run_frame)


def install() -> list[tuple[object, object]]:
    """Wrap ``run_frame`` of every registered source/map stage, ``run_scene`` of every scene stage
    and ``fit`` of every fit stage (idempotent); returns (module, original STAGE, original STAGES)."""
    from labelfactory.stages import stage_modules

    replaced = []
    for name in stage_modules():
        module = importlib.import_module(name)
        if getattr(module, _WRAPPED, None) is not None:
            continue
        stage, stages = getattr(module, "STAGE", None), getattr(module, "STAGES", None)
        setattr(module, _WRAPPED, (stage, stages))
        if stage is not None:
            module.STAGE = _wrap(stage)
        if stages is not None:
            module.STAGES = tuple(_wrap(st) for st in stages)
        replaced.append((module, stage, stages))
    return replaced


def uninstall(replaced: list[tuple[object, object, object]]) -> None:
    for module, stage, stages in replaced:
        if stage is not None:
            module.STAGE = stage
        if stages is not None:
            module.STAGES = stages
        delattr(module, _WRAPPED)


@contextmanager
def installed(plan_path: Path) -> Iterator[None]:
    """Fault hooks in this process for the duration of the block, reading ``plan_path``."""
    old = os.environ.get(PLAN_ENV)
    os.environ[PLAN_ENV] = str(plan_path)
    replaced = install()
    try:
        yield
    finally:
        uninstall(replaced)
        if old is None:
            os.environ.pop(PLAN_ENV, None)
        else:
            os.environ[PLAN_ENV] = old


def dask_setup(worker) -> None:  # noqa: ARG001 - dask preload hook
    install()



#: The CLI with the fault hooks installed: ``[sys.executable, "-c", FAULTY_CLI, *cli_args]``.
FAULTY_CLI = "from tests.distributed import faults; faults.install(); from labelfactory.cli import main; main()"


def kill_then_resume(cli_args: list[str], stage_dir: Path, faults: "Faults", shards: int,
                     timeout: float = 120.0) -> tuple[int, str]:
    """Run the CLI with ``cli_args`` under the planned faults, SIGKILL it as soon as ``stage_dir``
    has a finished shard (asserting it had done some but not all ``shards``), clear the faults and run
    it again to the end (asserting success). Returns (shards done before the kill, the resumed
    run's stderr)."""
    import signal
    import subprocess
    import sys

    from tests.distributed.pipeline import finished_shards

    cmd = [sys.executable, "-c", FAULTY_CLI, *cli_args]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None and finished_shards(stage_dir) < 1:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = finished_shards(stage_dir)
    assert 0 < done < shards, f"killed with {done} of {shards} shard(s) done"
    faults.clear()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return done, out.stderr

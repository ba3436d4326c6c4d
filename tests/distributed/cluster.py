"""A real dask cluster on loopback: one ``dask scheduler`` and ``dask worker`` processes.

Every process is started by :class:`LoopbackCluster` and killed by :meth:`LoopbackCluster.close`
(the fixtures call it in their teardown); every wait is bounded. The scheduler binds
``127.0.0.1`` on a free port it picks itself (``--port 0``) and publishes its address through a
scheduler file, so there is no port race; every HTTP endpoint binds a free loopback port too. Workers run one thread, no nanny (a killed worker stays
dead, as a lost machine would) and preload :mod:`tests.distributed.faults`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

FAULTS = Path(__file__).with_name("faults.py")
REPO = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 60.0
#: dask's HTTP endpoints (health, metrics) listen even with --no-dashboard, on 0.0.0.0:8787 by default
LOOPBACK_HTTP = ("--no-dashboard", "--dashboard-address", "127.0.0.1:0")


@dataclass
class Process:
    name: str
    proc: subprocess.Popen
    log: Path
    source: tuple = ()  # source_fingerprint() when it started

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def source_fingerprint() -> tuple:
    """(path, mtime) of every Python file of the package: workers started before an edit run stale code."""
    roots = [REPO / "labelfactory", REPO / "stages", REPO / "schemas"]
    return tuple(sorted((str(p), p.stat().st_mtime_ns) for root in roots for p in root.rglob("*.py")))


def process_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
                "DASK_DISTRIBUTED__WORKER__DAEMON": "False"})
    env.pop("DASK_SCHEDULER_ADDRESS", None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])  # tests.* on workers
    env.update(extra or {})
    return env


class LoopbackCluster:
    """``dask scheduler`` + ``dask worker`` processes on 127.0.0.1 under ``workdir``."""

    def __init__(self, workdir: Path, env: dict[str, str] | None = None):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.env = process_env(env)
        self.scheduler: Process | None = None
        self.workers: dict[str, Process] = {}
        self.address = ""
        self._client = None
        self._started = 0

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, args: list[str]) -> Process:
        log = self.workdir / f"{name}.log"
        fh = open(log, "wb")
        try:
            proc = subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=fh, stderr=subprocess.STDOUT,
                                    env=self.env, cwd=self.workdir, start_new_session=True)
        finally:
            fh.close()
        return Process(name, proc, log)

    def start(self, workers: int = 2) -> "LoopbackCluster":
        sched_file = self.workdir / "scheduler.json"
        sched_file.unlink(missing_ok=True)
        self.scheduler = self._spawn("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0", *LOOPBACK_HTTP,
                                                   "--scheduler-file", str(sched_file)])
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if not self.scheduler.alive():
                raise RuntimeError(f"dask scheduler exited:\n{self.scheduler.tail()}")
            try:
                self.address = json.loads(sched_file.read_text())["address"]
                break
            except (FileNotFoundError, ValueError, KeyError):
                time.sleep(0.05)
        else:
            raise TimeoutError(f"dask scheduler did not start:\n{self.scheduler.tail()}")
        assert self.address.startswith("tcp://127.0.0.1:"), self.address
        for _ in range(workers):
            self.add_worker()
        return self

    def add_worker(self, name: str | None = None, resources: str = "") -> str:
        """Start one worker (``resources`` e.g. ``"GPU=1"``), wait until it has joined; returns its address."""
        name = name or f"w{self._started}"
        self._started += 1
        args = ["worker", self.address, "--name", name, "--nthreads", "1", "--no-nanny", *LOOPBACK_HTTP,
                "--host", "127.0.0.1", "--memory-limit", "0", "--death-timeout", "60", "--preload", str(FAULTS)]
        if resources:
            args += ["--resources", resources]
        before = set(self.worker_addresses())
        self.workers[name] = self._spawn(name, args)
        self.workers[name].source = source_fingerprint()
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if not self.workers[name].alive():
                raise RuntimeError(f"dask worker {name} exited:\n{self.workers[name].tail()}")
            for addr, info in self.client.scheduler_info()["workers"].items():
                if info.get("name") == name and addr not in before:
                    return addr
            time.sleep(0.05)
        raise TimeoutError(f"dask worker {name} did not join:\n{self.workers[name].tail()}")

    def worker_pids(self) -> dict[int, str]:
        return {p.proc.pid: name for name, p in self.workers.items() if p.alive()}

    def kill(self, name: str) -> None:
        """SIGKILL one worker process (a lost machine) and reap it."""
        proc = self.workers[name].proc
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)

    def remove_dead_workers(self) -> None:
        for name in [n for n, p in self.workers.items() if not p.alive()]:
            del self.workers[name]

    def stop_stale_workers(self) -> None:
        """Stop workers started before the package's source changed (they would run old code)."""
        now = source_fingerprint()
        for name in [n for n, p in self.workers.items() if p.source != now]:
            self.stop_worker(name)

    def stop_worker(self, name: str) -> None:
        _stop(self.workers.pop(name).proc)
        self.wait_for(lambda: name not in self.worker_names(), what=f"worker {name} to leave")

    def close(self) -> None:
        if self._client is not None:
            try:
                self._client.close(timeout=10)
            except Exception:  # noqa: BLE001 - teardown must go on to kill the processes
                pass
            self._client = None
        for p in list(self.workers.values()):
            _stop(p.proc)
        if self.scheduler is not None:
            _stop(self.scheduler.proc)

    # ------------------------------------------------------------------ observing
    @property
    def client(self):
        if self._client is None:
            from distributed import Client

            self._client = Client(self.address, timeout="30s")
        return self._client

    def worker_addresses(self) -> list[str]:
        if not self.address or self.scheduler is None:
            return []
        return list(self.client.scheduler_info()["workers"])

    def worker_names(self) -> set[str]:
        return {info.get("name") for info in self.client.scheduler_info()["workers"].values()}

    def idle(self) -> bool:
        """No task executing on any worker, cancelled ones included: the orphans of a killed driver
        keep running (and writing) after the scheduler has forgotten them."""
        executing = self.client.run(_executing)
        return all(n == 0 for n in executing.values()) and all(not k for k in self.client.processing().values())

    def wait_for(self, condition, what: str, timeout: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            time.sleep(0.05)
        raise TimeoutError(f"timed out waiting for {what}; logs:\n" + "\n".join(
            f"--- {p.name}\n{p.tail(8)}" for p in [self.scheduler, *self.workers.values()] if p is not None))

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.tail()}" for p in [self.scheduler, *self.workers.values()] if p is not None)


def _executing(dask_worker) -> int:
    return len(dask_worker.state.executing)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 5 s; always reaps."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)

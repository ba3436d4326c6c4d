"""A driver never waits forever: no scheduler behind the port, a port that is not dask, a cluster
whose workers are all gone (issue #16 item 4). Each case ends in an ``error:`` line, bounded in
time, with no traceback. Servers bind loopback only and stop by themselves."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager

import pytest

import labelfactory.runtime.executor as executor_mod
from tests.distributed.pipeline import invoke, set_args

pytestmark = pytest.mark.distributed


@contextmanager
def _tcp_server(reply: bytes, seconds: float = 30.0):
    """A loopback TCP server that sends ``reply`` to every connection (an HTTP answer, a banner),
    keeps it open, and shuts down after ``seconds`` at the latest."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.2)
    stop = threading.Event()
    conns = []

    def serve():
        deadline = time.monotonic() + seconds
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            conns.append(conn)
            try:
                conn.sendall(reply)
            except OSError:
                pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{srv.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(5)
        for c in conns:
            c.close()
        srv.close()


@pytest.mark.parametrize("reply", [b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n", b"\xff" * 64 + b"SSH-2.0-banner\r\n"],
                         ids=["http", "banner"])
def test_a_port_that_is_not_a_dask_scheduler_fails_within_the_connect_timeout(reply, tiny_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(executor_mod, "CONNECT_TIMEOUT_S", 3.0)
    with _tcp_server(reply) as address:  # the server stops by itself after 30 s: a hang would end there
        result = invoke("run", *set_args(tmp_path / "run", tiny_dataset), "--until", "ingest", "--scheduler", address)
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), f"uncaught {result.exception!r}"
    assert address in result.output and "fix:" in result.output


def test_a_cluster_without_live_workers_fails_in_bounded_time(tiny_dataset, tmp_path, monkeypatch):
    from distributed import LocalCluster

    monkeypatch.setattr(executor_mod, "NO_WORKERS_TIMEOUT_S", 3.0)
    monkeypatch.setattr(executor_mod, "POLL_S", 0.5)
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        result = invoke("run", *set_args(tmp_path / "run", tiny_dataset), "--until", "ingest",
                        "--scheduler", cluster.scheduler_address)
    assert result.exit_code == 1, result.output
    assert "no live worker for 3 s" in result.output and "fix:" in result.output  # the watchdog, not a hang

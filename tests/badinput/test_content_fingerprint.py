"""A sensor file edited in place with its size kept and its mtime set back: the default ``stat``
fingerprint (path, size, mtime) cannot see it, which is the documented price of its speed;
``run.fingerprint = "content"`` hashes the bytes and recomputes the frame's shard."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

from labelfactory.data.checks import content_digest, fingerprint_mode, fingerprint_of
from tests.distributed.pipeline import invoke, set_args


def _edit_keeping_size_and_mtime(path) -> None:
    st = os.stat(path)
    pts = np.fromfile(path, dtype=np.float32)
    pts[3] += 1.0  # one intensity
    pts.tofile(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(path).st_size == st.st_size and os.stat(path).st_mtime_ns == st.st_mtime_ns


def _ingest_counts(output: str) -> tuple[int, int]:
    m = re.search(r"ingest: \d+ shard\(s\), (\d+) reused, (\d+) computed", output)
    assert m, output
    return int(m.group(1)), int(m.group(2))


@pytest.mark.parametrize("mode, counts", [("stat", (2, 0)), ("content", (1, 1))])
def test_a_same_size_edit_with_the_mtime_restored(mode, counts, dataset, tmp_path):
    args = [*set_args(tmp_path / "run", dataset.root, 2), "--set", f'run.fingerprint="{mode}"', "--until", "ingest"]
    first = invoke("run", *args)
    assert first.exit_code == 0, first.output
    _edit_keeping_size_and_mtime(dataset.lidar(0))
    again = invoke("run", *args)
    assert again.exit_code == 0, again.output
    assert _ingest_counts(again.output) == counts, again.output


def test_the_default_fingerprint_is_unchanged_and_content_adds_the_digest(tmp_path):
    """``stat`` mode hashes exactly (path, size, mtime) as before (cache keys of existing runs
    stay valid); ``content`` differs, and the digest is cached until the file is written."""
    f = tmp_path / "a.bin"
    f.write_bytes(b"x" * 100)
    st = os.stat(f)
    import hashlib

    expected = hashlib.sha256(b"kind")
    expected.update(b"{}")
    expected.update(repr((str(f), st.st_size, st.st_mtime_ns)).encode())
    assert fingerprint_of("kind", {}, [f]) == expected.hexdigest()
    with fingerprint_mode("content"):
        content = fingerprint_of("kind", {}, [f])
    assert content != expected.hexdigest()
    assert content_digest(f) == hashlib.sha256(b"x" * 100).hexdigest()
    f.write_bytes(b"y" * 100)
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert content_digest(f) == hashlib.sha256(b"y" * 100).hexdigest()  # ctime moved: hashed again
    with fingerprint_mode("content"):
        assert fingerprint_of("kind", {}, [f]) != content
    assert fingerprint_of("kind", {}, [f]) == expected.hexdigest()  # the mode ends with its block

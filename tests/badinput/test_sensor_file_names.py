"""Sensor files whose names are not valid UTF-8 (bytes such as ``0xff``, which Python holds as a
surrogate-escaped ``str``): OpenCV's ``imread``/``imwrite`` crash the process on such a name, so
every image goes through :mod:`labelfactory.imageio` (bytes in, bytes out)."""

from __future__ import annotations

import os
import subprocess

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from labelfactory.imageio import read_image, write_image
from tests.distributed.cluster import process_env
from tests.distributed.pipeline import cli, set_args

#: a file name with a byte that is not UTF-8, as Python's file-system codec hands it out
ODD_NAME = os.fsdecode(b"cam-\xff\xfe-back.jpg")


def _rename_image(d, k: int, camera: str = "CAM_BACK") -> str:
    """Rename frame ``k``'s ``camera`` image to :data:`ODD_NAME` and point sample_data at it."""
    old = d.image(k, camera)
    new = old.with_name(ODD_NAME)
    os.rename(old, new)
    rel = str(old.relative_to(d.root))
    records = d.records("sample_data")
    for r in records:
        if r["filename"] == rel:
            r["filename"] = str(new.relative_to(d.root))
    d.write_records("sample_data", records)
    return str(new)


@pytest.mark.parametrize("mode, code", [("fail", 1), ("skip", 3)])
def test_an_image_with_a_non_utf8_name_is_an_error_not_a_crash(mode, code, dataset, tmp_path):
    """Ingest decodes the image (through bytes) and then refuses the name, which the frame index
    cannot store as text, with an ``error:`` naming the file escaped; ``--on-error skip`` fails
    only that frame. Run in a child process: the unfixed ``cv2.imread`` on this name ends it with
    a segfault (exit -11), in both modes."""
    _rename_image(dataset, 0)
    run_dir = tmp_path / "run"
    done = subprocess.run(cli("run", *set_args(run_dir, dataset.root, 2), "--until", "ingest", "--on-error", mode),
                          capture_output=True, text=True, timeout=300, env=process_env())
    assert done.returncode == code, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr
    failures = pq.read_table(run_dir / "_failures.parquet").to_pylist()
    assert [f["frame_id"] for f in failures] == [dataset.frame_ids[0]] and failures[0]["error"] == "DataError"
    message = failures[0]["message"] + (done.stderr if mode == "fail" else "")
    assert "not valid UTF-8" in message and "cam-\\xff\\xfe-back.jpg" in message, message
    assert mode == "skip" or "rename the file" in done.stderr
    if mode == "skip":
        rows = pq.read_table(run_dir / "ingest").column("frame_id").to_pylist()
        assert sorted(rows) == sorted(dataset.frame_ids[1:])


def test_the_image_readers_accept_a_non_utf8_name(dataset):
    """The adapter's size check, ingest's decode, the models' camera loader and the viz reader
    all read the renamed image (each crashed on it before)."""
    from labelfactory.data.checks import read_image_size
    from labelfactory.data.nuscenes import NuScenesAdapter
    from labelfactory.models.batch import load_camera_image
    from labelfactory.viz.camera import _read_image
    from stages.ingest import _check_image

    odd = _rename_image(dataset, 0)
    frame = NuScenesAdapter(dataset.root, "v1.0-synthetic").load(dataset.frame_ids[0])
    cam = frame.camera("CAM_BACK")
    assert cam.image_path == odd
    assert read_image_size(odd) == (cam.width, cam.height)
    _check_image(cam)
    assert load_camera_image(cam).shape == (cam.height, cam.width, 3)
    assert _read_image(cam, frame.frame_id, 1.0).shape == (cam.height, cam.width, 3)


def test_read_and_write_through_bytes_match_opencv(tmp_path):
    """Same pixels as ``cv2.imread`` and the same file bytes as ``cv2.imwrite`` (ASCII names),
    and the same on a non-UTF-8 name; None/False where OpenCV returns None/False."""
    img = np.random.default_rng(0).integers(0, 255, (12, 17, 3), dtype=np.uint8)
    plain = tmp_path / "plain.png"
    assert cv2.imwrite(str(plain), img)
    odd = tmp_path / os.fsdecode(b"odd-\xff.png")
    assert write_image(odd, img)
    assert odd.read_bytes() == plain.read_bytes()
    np.testing.assert_array_equal(read_image(odd), cv2.imread(str(plain)))
    np.testing.assert_array_equal(read_image(odd, cv2.IMREAD_UNCHANGED), cv2.imread(str(plain), cv2.IMREAD_UNCHANGED))
    jpg = tmp_path / "a.jpg"
    assert write_image(jpg, img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    np.testing.assert_array_equal(read_image(jpg), cv2.imread(str(jpg)))
    (tmp_path / "junk.png").write_bytes(b"not an image")
    (tmp_path / "empty.png").write_bytes(b"")
    assert read_image(tmp_path / "junk.png") is None and read_image(tmp_path / "empty.png") is None
    assert read_image(tmp_path / "missing.png") is None and read_image(tmp_path) is None
    assert not write_image(tmp_path / "no-folder" / "x.png", img)
    assert not write_image(tmp_path / "x.notanimage", img)

"""``Frame.with_sweeps(k)``, the one selection behind every stage's ``sweeps`` key: the keyframe and
its k - 1 newest past sweeps, equal to the devkit's multisweep math with ``nsweeps = k`` and to a
dataset read with ``dataset.sweeps = k``; 1 is the keyframe file as read; more than the dataset
accumulated is an error naming both keys."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.frame import load_points
from labelfactory.errors import DataError
from tests.data.sweep_tables import devkit_multisweep


def _frame(built, sweeps: int):
    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(built.root), version=built.version, sweeps=sweeps))
    return adapter.load(built.samples[1])


@pytest.mark.parametrize("k", [2, 3])
def test_k_sweeps_are_the_newest_and_equal_the_devkit(swept, k):
    frame = _frame(swept, 4)
    points, lag = frame.with_sweeps(k).points_and_lag()
    ref, times = devkit_multisweep(swept.root, swept.version, swept.samples[1], k)
    np.testing.assert_allclose(points[:, :4], ref.T, rtol=0, atol=1e-6)
    np.testing.assert_allclose(lag, times[0], rtol=0, atol=1e-6)
    for a, b in zip((points, lag), _frame(swept, k).points_and_lag()):
        np.testing.assert_array_equal(a, b)
    assert len(np.unique(lag)) == k and lag.max() < frame.points_and_lag()[1].max()


def test_one_sweep_is_the_keyframe_file_as_read(swept):
    frame = _frame(swept, 4)
    raw = load_points(frame.lidar_path, "nuscenes_bin")
    one = frame.with_sweeps(1)
    assert one.nsweeps == 1 and one.sweeps == ()
    np.testing.assert_array_equal(one.points(), raw)  # no remove_close: what dataset.sweeps = 1 reads
    np.testing.assert_array_equal(one.points(), _frame(swept, 1).points())


def test_unset_or_all_is_the_frame_itself(swept):
    frame = _frame(swept, 4)
    assert frame.with_sweeps(None) is frame and frame.with_sweeps(4) is frame


def test_the_newest_are_chosen_by_timestamp_not_by_position(swept):
    frame = _frame(swept, 4)
    oldest_first = replace(frame, sweeps=frame.sweeps[::-1])
    newest = max(frame.sweeps, key=lambda s: s.timestamp)
    assert oldest_first.with_sweeps(2).sweeps == (newest,)


def test_more_sweeps_than_the_dataset_accumulates_is_an_error_naming_both_keys(swept):
    frame = _frame(swept, 4)
    with pytest.raises(DataError, match="asks for 5 LiDAR sweeps but the dataset accumulates dataset.sweeps = 4") as err:
        frame.with_sweeps(5)
    assert "dataset.sweeps to 5" in err.value.fix and "gbs.sweeps" in err.value.fix
    with pytest.raises(DataError, match=">= 1"):
        frame.with_sweeps(0)


def test_the_teacher_stages_read_the_frame_with_their_sweeps(swept):
    """teacher_heatmaps (as refine and the teacher's training samples) runs the teacher on
    ``frame.with_sweeps(section.sweeps)``: 1 gives the output of a one-sweep dataset, unset reads
    the past sweeps too (a different input, other heatmaps)."""
    import pyarrow as pa

    from labelfactory.config import load_config
    from labelfactory.models import InputSpec, TeacherConfig
    from labelfactory.models.checkpoint import build_model
    from labelfactory.runtime.stage import FrameContext
    from labelfactory.stages import teacher_heatmaps

    teacher = build_model(TeacherConfig.tiny(lidar=True), seed=0).eval()
    state = (teacher, InputSpec.for_teacher(teacher.cfg))

    def heatmaps(frame, **section) -> pa.Table:
        cfg = teacher_heatmaps.TeacherHeatmapsConfig(k=16, **section)
        return teacher_heatmaps.run_frame(FrameContext(frame.frame_id, frame, cfg, load_config(), {}, {}, state))

    swept4, one = _frame(swept, 4), _frame(swept, 1)
    assert heatmaps(swept4, sweeps=1).equals(heatmaps(one))
    assert not heatmaps(swept4).equals(heatmaps(one))

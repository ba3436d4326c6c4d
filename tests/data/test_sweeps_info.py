"""nuscenes-info past sweeps (v2 ``lidar_sweeps``, v1 ``sweeps``): equal to the devkit's multisweep
math on the same real-calibration tables; the shipped real frame (no sweep files) reads as before."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.frame import load_points
from labelfactory.errors import DataError
from tests.data.data_fixture_paths import NUSCENES_DEMO
from tests.data.sweep_tables import devkit_multisweep, write_swept_info

TOKEN = "ca9a282c9e77460f8360f564131a8af5"


def _info_adapter(root, sweeps: int, info_file: str = ""):
    return make_adapter(DatasetConfig(kind="nuscenes-info", root=str(root), info_file=info_file, sweeps=sweeps))


@pytest.mark.parametrize("form", ["v2", "v2-lidar2sensor", "v1"])
@pytest.mark.parametrize("nsweeps", [3, 10])
def test_info_sweeps_equal_the_devkit_multisweep(swept, form, nsweeps):
    write_swept_info(swept, NUSCENES_DEMO, form)
    frame = _info_adapter(swept.root, nsweeps, "swept.pkl").load(TOKEN)
    assert len(frame.sweeps) == min(nsweeps - 1, 4)
    points, lag = frame.points_and_lag()
    ref, times = devkit_multisweep(swept.root, swept.version, swept.samples[1], nsweeps)
    np.testing.assert_allclose(points[:, :4], ref.T, rtol=0, atol=1e-6)
    np.testing.assert_allclose(lag, times[0], rtol=0, atol=1e-6)


def test_the_shipped_frame_reads_as_before_with_one_sweep():
    frame = _info_adapter(NUSCENES_DEMO, 1).load(TOKEN)
    assert frame.nsweeps == 1 and frame.sweeps == ()
    np.testing.assert_array_equal(frame.points(), load_points(frame.lidar_path, "nuscenes_bin"))
    assert frame.points().shape == (34688, 5)


def test_the_shipped_frame_with_more_sweeps_says_it_lists_none():
    with pytest.raises(DataError, match="dataset.sweeps = 10 needs the entry's past LiDAR sweeps") as err:
        _info_adapter(NUSCENES_DEMO, 10).load(TOKEN)
    assert TOKEN in err.value.where and "dataset.sweeps = 1" in err.value.fix

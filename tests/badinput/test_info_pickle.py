"""A nuscenes-info ``.pkl`` that carries code instead of data: loading it (by the adapter, or by
any command that builds the adapter, ``status`` included) runs nothing and is refused with an
error naming the class the file references."""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from labelfactory.data.safe_pickle import load_data_pickle
from labelfactory.errors import DataError
from tests.distributed.pipeline import invoke

DEMO = Path(__file__).resolve().parents[1] / "fixtures" / "real" / "nuscenes_demo"


class _Payload:
    """Unpickles as ``func(*args)``."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _payloads(marker: Path) -> dict[str, tuple[object, str]]:
    """name -> (object whose unpickling would create ``marker``, the global the refusal names)."""
    return {
        "os.system": (_Payload(os.system, f"touch {marker}"), f"{os.system.__module__}.system"),
        "builtins.exec": (_Payload(exec, f"open({str(marker)!r}, 'w').close()"), "builtins.exec"),
        "subprocess.Popen": (_Payload(subprocess.Popen, ["touch", str(marker)]), "subprocess.Popen"),
        "a method (Path.touch)": (_Payload(Path.touch, marker), "builtins.getattr"),
    }


def _info_with(payload: object) -> dict:
    """The demo info file with ``payload`` hidden in one entry."""
    info = pickle.loads(next(DEMO.glob("*.pkl")).read_bytes())
    info["data_list"][0]["images"]["CAM_FRONT"]["extra"] = payload
    return info


@pytest.mark.parametrize("name", ["os.system", "builtins.exec", "subprocess.Popen", "a method (Path.touch)"])
def test_a_payload_pickle_runs_nothing_and_names_the_class(name, tmp_path):
    from labelfactory.data.nuscenes_info import NuScenesInfoAdapter

    marker = tmp_path / "pwned"
    payload, qualname = _payloads(marker)[name]
    root = tmp_path / "data"
    root.mkdir()
    (root / "infos.pkl").write_bytes(pickle.dumps(_info_with(payload), protocol=2))
    with pytest.raises(DataError) as err:
        NuScenesInfoAdapter(root)
    assert qualname in err.value.message and "not plain data" in err.value.message
    assert str(root / "infos.pkl") in str(err.value)
    assert not marker.exists(), "the info file's payload ran"


def test_status_on_a_payload_pickle_runs_nothing(tmp_path):
    """A read-only command: ``status`` builds the adapter, so it reads the info, but runs nothing."""
    marker = tmp_path / "pwned"
    root = tmp_path / "data"
    root.mkdir()
    (root / "infos.pkl").write_bytes(pickle.dumps(_info_with(_payloads(marker)["os.system"][0])))
    result = invoke("status", "--set", f'run.dir="{tmp_path / "run"}"', "--set", 'dataset.kind="nuscenes-info"',
                    "--set", f'dataset.root="{root}"')
    assert result.exit_code != 0 and "Traceback" not in result.output, result.output
    assert "not plain data" in result.output and "system" in result.output, result.output
    assert not marker.exists(), "status ran the info file's payload"


@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_data_pickles_load_unchanged(protocol, tmp_path):
    """What mmdetection3d infos hold (containers, numbers, numpy arrays, dtypes and scalars) loads
    equal to ``pickle.load``, for old and new protocols; the demo info file loads."""
    data = {"metainfo": {"categories": {"car": 0}, "version": "v1.0"},
            "data_list": [{"token": "t", "m": np.eye(4), "v": np.float32(1.5), "i": np.int64(3), "ok": True,
                           "t": (1, 2.5, None), "s": {"a"}, "b": b"\x00\xff", "o": np.array(["x", 1], dtype=object),
                           "f": np.zeros((2, 3), np.float32)}]}
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    got = load_data_pickle(path)
    assert pickle.dumps(got, protocol=4) == pickle.dumps(pickle.loads(path.read_bytes()), protocol=4)
    demo = next(DEMO.glob("*.pkl"))
    assert pickle.dumps(load_data_pickle(demo)) == pickle.dumps(pickle.loads(demo.read_bytes()))


def test_a_garbled_pickle_is_a_data_error(tmp_path):
    path = tmp_path / "x.pkl"
    shutil.copyfile(next(DEMO.glob("*.pkl")), path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match="unreadable"):
        load_data_pickle(path, "info file")

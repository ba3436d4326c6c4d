"""A nuscenes-info ``.pkl`` swapped for a payload pickle after the run: ``status`` does not
unpickle it while it is older than the ingest records (it judges ingest by them), ``config``,
``report``, ``eval``, ``viz`` and ``export`` never do, and ``status`` and ``run`` refuse a newer
one naming the class it references; in no case does the payload run."""

from __future__ import annotations

import os
import pickle
import time

from tests.badinput.test_info_pickle import _payloads
from tests.distributed.pipeline import invoke, status_rows
from tests.distributed.test_info_read_once import info_dataset


def test_readers_do_not_unpickle_the_info_and_the_run_refuses_it(tmp_path):
    root = info_dataset(tmp_path / "data")
    args = ["--set", f'run.dir="{tmp_path / "run"}"', "--set", "run.shard_size=2", "--set", 'dataset.kind="nuscenes-info"',
            "--set", f'dataset.root="{root}"']
    done = invoke("run", *args, "--until", "gbs")
    assert done.exit_code == 0, done.output

    marker = tmp_path / "pwned"
    payload, qualname = _payloads(marker)["os.system"]
    pkl = next(root.glob("*.pkl"))
    info = pickle.loads(pkl.read_bytes())
    info["data_list"][0]["images"]["CAM_FRONT"]["extra"] = payload
    pkl.write_bytes(pickle.dumps(info))
    an_hour_ago = time.time() - 3600
    os.utime(pkl, (an_hour_ago, an_hour_ago))  # as old as an info file copied before the run

    status = invoke("status", *args)
    assert status.exit_code == 0, status.output
    rows = status_rows(status.output)
    assert rows["ingest"]["done"] == rows["ingest"]["total"] == "2" and rows["gbs"]["stale"] == "0", status.output
    assert f"{pkl.name} is older than them and was not read" in status.output
    report = invoke("report", "proposals", *args, "--stage", "gbs")
    assert report.exit_code == 0, report.output
    evaluation = invoke("eval", *args, "--stage", "gbs")
    assert evaluation.exit_code == 0, evaluation.output
    assert not marker.exists(), "a read-only command ran the info file's payload"

    os.utime(pkl)  # edited after the run: the readers still never open it
    for command in (["config"], ["report", "proposals", "--stage", "gbs"], ["eval", "--stage", "gbs"],
                    ["viz", "--stage", "gbs", "--frames", "1", "--no-cameras"],
                    ["export", "--format", "nuscenes-submission", "--stage", "gbs"]):
        result = invoke(*command, *args)
        assert result.exit_code == 0, (command, result.output)
    assert not marker.exists(), "a read-only command ran the info file's payload"
    for command in (["status"], ["run", "--until", "gbs"]):  # they read it (restricted) and name what was refused
        result = invoke(*command, *args)
        assert result.exit_code != 0 and "Traceback" not in result.output, result.output
        assert "not plain data" in result.output and qualname.split(".")[-1] in result.output, result.output
    assert not marker.exists(), "the info file's payload ran"

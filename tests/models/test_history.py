"""labelfactory.models.history: the crash-safe per-step loss log and its summary."""

from __future__ import annotations

from labelfactory.models.history import HistoryLog, history_summary


def test_history_log_keeps_the_last_record_of_each_step(tmp_path):
    log = HistoryLog(tmp_path)
    for step in range(4):
        log(step, {"loss": 10.0 - step})
    for step in (2, 3):  # a resumed run logs the steps after its checkpoint again
        log(step, {"loss": 1.0 * step})
    with open(log.path, "a") as fh:
        fh.write('{"step": 4, "lo')  # cut short by a crash
    history = log.read()
    assert [h["step"] for h in history] == [0, 1, 2, 3] and [h["loss"] for h in history] == [10.0, 9.0, 2.0, 3.0]
    summary = history_summary(history, every=2)
    assert summary["steps"] == 4 and [b["loss"] for b in summary["blocks"]] == [9.5, 2.5]

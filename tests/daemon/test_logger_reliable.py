"""Events and attachments never take the bulk data's drop path: a full pipe drops
ticks, never a FAULT; ``Logger.attach`` puts a file into the current part."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).parent))
from test_logger import log_tick, make_ticks, read_log, start, writer_pid  # noqa: E402


def events_of(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/events"])]


def test_a_fault_event_logged_into_a_full_pipe_reaches_the_file(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    ticks = make_ticks(2000)
    log = start(path, queue_bytes=16384)
    pid = writer_pid(log)
    os.kill(pid, signal.SIGSTOP)  # a stalled writer: nobody reads the pipe
    try:
        results = [log_tick(log, t) for t in ticks[:400]]
        assert not all(results) and log.drops > 0  # the pipe is full: ticks are dropped
        stamp = ticks[400].stamp
        log.log_event(stamp, "fault", from_state="RUNNING", to_state="FAULT",
                      reason="workspace: z above the limit", detail={"z_mm": "171.2"})
        for t in ticks[400:600]:  # still full: the event waits, bulk data is dropped
            log_tick(log, t)
    finally:
        os.kill(pid, signal.SIGCONT)
    for t in ticks[600:]:
        log_tick(log, t)
    summary = log.close(timeout_s=30)
    assert summary is not None and summary.invalid_records == 0
    faults = [e for e in events_of(path) if e["kind"] == "fault"]
    assert len(faults) == 1
    assert faults[0]["to_state"] == "FAULT" and faults[0]["detail"] == {"z_mm": "171.2"}
    assert faults[0]["stamp"] == {"sec": stamp // 10**9, "nsec": stamp % 10**9}
    # the bulk data that did get through decodes whole, ticks never cut in half
    got = read_log(path).ticks()
    assert got and all(len(v) == 5 for v in got.values())


def test_events_still_waiting_at_close_are_handed_off(tmp_path: Path) -> None:
    path = tmp_path / "late.mcap"
    log = start(path, queue_bytes=16384)
    pid = writer_pid(log)
    os.kill(pid, signal.SIGSTOP)
    try:
        for t in make_ticks(400):
            log_tick(log, t)
        log.log_event(1, "estop", reason="estop requested")
        log.flush_tick()
    finally:
        os.kill(pid, signal.SIGCONT)
    assert log.close(timeout_s=30) is not None
    assert [e["kind"] for e in events_of(path)] == ["estop"]


def test_attach_puts_a_file_into_the_current_part_mid_run(tmp_path: Path) -> None:
    path = tmp_path / "att.mcap"
    ticks = make_ticks(300)
    log = start(path, rotate_s=0.1)
    for t in ticks[:150]:
        assert log_tick(log, t)
    loaded = b'{"loaded": "over the socket", "w": [1, 2, 3]}' * 100
    assert log.attach("loaded-skill.json", loaded)
    for t in ticks[150:]:
        assert log_tick(log, t)
    log.close()
    files = log.files()
    assert len(files) == 3
    found = {}
    for i, f in enumerate(files):
        with open(f, "rb") as fh:
            for a in make_reader(fh).iter_attachments():
                found.setdefault(a.name, []).append((i, a))
    assert [i for i, _ in found["skill.json"]] == [0, 1, 2]  # the start's attachments: every part
    [(part, att)] = found["loaded-skill.json"]  # the loaded one: in the part that was live
    assert part == 1 and att.data == loaded and att.media_type == "application/json"
    assert att.log_time == ticks[149].stamp  # stamped with the latest tick


def test_attach_into_a_full_pipe_is_not_dropped(tmp_path: Path) -> None:
    path = tmp_path / "att_full.mcap"
    log = start(path, queue_bytes=16384)
    pid = writer_pid(log)
    big = bytes(range(256)) * 1024  # 256 KiB: more than the pipe holds
    os.kill(pid, signal.SIGSTOP)
    try:
        for t in make_ticks(200):
            log_tick(log, t)
        assert log.attach("big.bin", big, stamp_ns=5)
        log.flush_tick()
    finally:
        os.kill(pid, signal.SIGCONT)
    for t in make_ticks(200, t0=10**12):
        log_tick(log, t)
    assert log.close(timeout_s=30) is not None
    with open(path, "rb") as fh:
        atts = {a.name: a for a in make_reader(fh).iter_attachments()}
    assert atts["big.bin"].data == big and atts["big.bin"].log_time == 5

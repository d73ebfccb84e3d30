"""Tests of the MCAP run logger: reflexd.daemon.runlog.logger (control side) and
reflexd.daemon.runlog.writer (writer process).

Files are read back with mcap's non-seeking StreamReader (what survives a cut),
plus the seeking reader's summary for files that must be complete. Values are
compared bit for bit. Waits poll for a condition with a generous deadline
(they fail only when the condition never comes), never for a duration.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema

from reflexd.daemon.runlog import schemas
from reflexd.daemon.runlog.logger import Logger
from reflexd.daemon.runlog.readable import ReadableRecords
from reflexd.daemon.runlog.records import (
    ARM_STATE,
    COMMAND,
    MAX_EVENT_STR,
    REFERENCE,
    STIFFNESS,
    SUPERVISOR_STATE_NAMES,
    TIMING,
    StiffnessSource,
)
from reflexd.drivers.types import EmgBatch

T0_NS = 1_712_345_678_901_234_567  # beyond 2**53: a double would round it
PERIOD_NS = 1_000_000
SKILL = b'{"version": 1, "weights": [0.25, -1e-300]}\n'
CONFIG = 'rate_hz = 1000\n[log]\npath = "run.mcap"\n'
TICK_TOPICS = ("/arm/state", "/arm/command", "/reference", "/emg/stiffness", "/loop/timing")
TICK_BYTES = ARM_STATE.size + COMMAND.size + REFERENCE.size + STIFFNESS.size + TIMING.size


# ---------------------------------------------------------------- helpers

@dataclass
class Tick:
    """What one tick logs, with the values the file must hold."""

    k: int
    stamp: int
    q: np.ndarray
    qd: np.ndarray
    g: np.ndarray
    buttons: int
    p: np.ndarray
    tau: np.ndarray
    tau_u: np.ndarray
    tau_hat: np.ndarray
    kimp: np.ndarray
    r: np.ndarray
    sat: np.ndarray
    state: int
    p_ref: np.ndarray
    v_ref: np.ndarray
    a_ref: np.ndarray
    q_ref: np.ndarray
    x_ref: float
    stiffness: float
    activation: float
    source: int
    lateness: int
    cost: int
    overruns: int


def make_ticks(n: int, seed: int = 1, t0: int = T0_NS) -> list[Tick]:
    """``n`` ticks of random values, with awkward floats (-0.0, subnormal, huge, 1/3)."""
    rng = np.random.default_rng(seed)

    def v3() -> np.ndarray:
        return rng.normal(size=3) * 10.0 ** rng.integers(-6, 4, size=3)

    out = []
    for k in range(n):
        t = Tick(k=k, stamp=t0 + k * PERIOD_NS, q=v3(), qd=v3(), g=v3(),
                 buttons=int(rng.integers(0, 4)), p=v3(), tau=v3(), tau_u=v3(), tau_hat=v3(),
                 kimp=v3(), r=v3(), sat=rng.random(3) < 0.5, state=int(rng.integers(0, 6)),
                 p_ref=v3(), v_ref=v3(), a_ref=v3(), q_ref=v3(), x_ref=float(rng.random()),
                 stiffness=float(rng.random()), activation=float(rng.random()),
                 source=int(rng.integers(0, 3)), lateness=int(rng.integers(-5000, 10**6)),
                 cost=int(rng.integers(0, 10**6)), overruns=k // 100)
        if k == 3:
            t.q[0], t.q[1], t.q[2] = -0.0, 5e-324, 1.7976931348623157e308
            t.x_ref = 1.0 / 3.0
        out.append(t)
    return out


def log_tick(log: Logger, t: Tick) -> bool:
    """The five per-tick records, then the hand-off."""
    log.log_arm_state(t.stamp, t.q, t.qd, t.g, t.buttons, t.p)
    log.log_command(t.stamp, t.tau, t.tau_u, t.tau_hat, t.kimp, t.r, t.sat, t.state)
    log.log_reference(t.stamp, t.p_ref, t.v_ref, t.a_ref, t.q_ref, t.x_ref)
    log.log_stiffness(t.stamp, t.stiffness, t.activation, t.source)
    log.log_timing(t.stamp, t.k, t.lateness, t.cost, t.overruns)
    return log.flush_tick()


def log_all(log: Logger, ticks: list[Tick]) -> None:
    """Log every tick of ``ticks``; each hand-off must succeed."""
    for t in ticks:
        assert log_tick(log, t), t.stamp


def writer_pid(log: Logger) -> int:
    """The pid of the logger's writer process (which it must have)."""
    pid = log.writer_pid
    assert pid is not None
    return pid


def bits(x: Any) -> bytes:
    """Exact float64 bits (so -0.0 != 0.0 and every ulp counts)."""
    return np.asarray(x, dtype=np.float64).tobytes()


def stamp_json(ns: int) -> dict[str, int]:
    return {"sec": ns // 10**9, "nsec": ns % 10**9}


def check_tick(t: Tick, msgs: dict[str, dict[str, Any]], drops: int | None = 0) -> None:
    """The five messages of tick ``t`` hold exactly what was logged."""
    a, c, r, s, tm = (msgs[topic] for topic in TICK_TOPICS)
    for m in (a, c, r, s, tm):
        assert m["stamp"] == stamp_json(t.stamp)
        assert schemas.stamp_from_json(m["stamp"]) == t.stamp
    assert bits(a["q_rad"]) == bits(t.q) and bits(a["qd_rad_s"]) == bits(t.qd)
    assert bits(a["gimbal_rad"]) == bits(t.g) and bits(a["p_board_tool_m"]) == bits(t.p)
    assert a["buttons"] == t.buttons
    for key, val in (("tau_nm", t.tau), ("tau_unclamped_nm", t.tau_u),
                     ("tau_e_hat_nm", t.tau_hat), ("k_imp_nm_s_rad", t.kimp), ("r_rad_s", t.r)):
        assert bits(c[key]) == bits(val), key
    assert c["saturated"] == [bool(x) for x in t.sat]
    assert c["supervisor_state"] == SUPERVISOR_STATE_NAMES[t.state]
    for key, val in (("p_board_m", t.p_ref), ("v_board_m_s", t.v_ref),
                     ("a_board_m_s2", t.a_ref), ("q_rad", t.q_ref)):
        assert bits(r[key]) == bits(val), key
    assert bits(r["stiffness"]) == bits(t.x_ref)
    assert bits([s["stiffness"], s["activation"]]) == bits([t.stiffness, t.activation])
    assert s["source"] == schemas.STIFFNESS_SOURCES[t.source]
    assert (tm["k"], tm["lateness_ns"], tm["tick_cost_ns"], tm["overruns"]) == \
        (t.k, t.lateness, t.cost, t.overruns)
    if drops is not None:
        assert tm["log_drops"] == drops


@dataclass
class Read:
    """What a sequential pass over one file found."""

    messages: dict[str, list[tuple[Message, dict[str, Any]]]] = field(
        default_factory=lambda: defaultdict(list))
    channels: dict[str, tuple[str, str, dict[str, Any]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    complete: bool = False

    def by_stamp(self, topic: str) -> dict[int, dict[str, Any]]:
        return {m.log_time: d for m, d in self.messages[topic]}

    def ticks(self) -> dict[int, dict[str, dict[str, Any]]]:
        """stamp -> {topic: message} for the five tick channels."""
        out: dict[int, dict[str, dict[str, Any]]] = defaultdict(dict)
        for topic in TICK_TOPICS:
            for ns, d in self.by_stamp(topic).items():
                out[ns][topic] = d
        return out


def read_log(path: Path) -> Read:
    """Read ``path`` with the non-seeking reader, up to the first unreadable byte."""
    out = Read()
    schema_of: dict[int, Schema] = {}
    topic_of: dict[int, str] = {}
    with open(path, "rb") as f:
        for rec in ReadableRecords(f, os.fstat(f.fileno()).st_size):  # a cut-off file ends anywhere
            if isinstance(rec, Schema):
                schema_of[rec.id] = rec
            elif isinstance(rec, Channel):
                s = schema_of[rec.schema_id]
                out.channels[rec.topic] = (s.name, f"{s.encoding}/{rec.message_encoding}",
                                           json.loads(s.data))
                topic_of[rec.id] = rec.topic
            elif isinstance(rec, Message):
                out.messages[topic_of[rec.channel_id]].append((rec, json.loads(rec.data)))
            elif isinstance(rec, Metadata):
                out.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                out.attachments[rec.name] = rec
            elif isinstance(rec, Footer):
                out.complete = True
    return out


def summary_of(path: Path) -> Any:
    """The seeking reader's summary (None when the file has none or no footer)."""
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary()
        except Exception:  # noqa: BLE001 - a cut-off file has no valid footer
            return None


def read_finished_log(path: Path, ticks: list[Tick]) -> Read:
    """Read ``path``, asserting that it is finished (footer and summary) and holds
    exactly ``ticks``, every one bit for bit; returns what was read."""
    rd = read_log(path)
    assert rd.complete and summary_of(path) is not None
    got = rd.ticks()
    assert sorted(got) == [t.stamp for t in ticks]
    for t in ticks:
        check_tick(t, got[t.stamp])
    return rd


def wait_until(cond: Callable[[], bool], what: str, timeout_s: float = 15.0) -> None:
    """Poll ``cond`` until it holds; fail (naming ``what``) if it never does."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up waiting for {what}")
        time.sleep(0.01)


def start(path: Path, **kw: Any) -> Logger:
    return Logger.start(path, CONFIG, {"skill_sha256": "ab12"}, {"skill.json": SKILL},
                        t0_ns=T0_NS, **kw)


def pid_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


# ---------------------------------------------------------------- round trip

def test_ticks_round_trip_exactly_with_metadata_and_attachment(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    ticks = make_ticks(300)
    log = start(path)
    assert log.writer_alive()
    log_all(log, ticks)
    summary = log.close()
    assert summary is not None and summary.end_reason == "close"
    assert summary.files == (str(path),) and summary.messages == 5 * len(ticks)
    assert summary.control_drops == 0 and summary.invalid_records == 0
    assert log.drops == 0 and log.records_sent == 5 * len(ticks)

    rd = read_finished_log(path, ticks)
    for topic in TICK_TOPICS:
        msgs = [m for m, _ in rd.messages[topic]]
        assert [m.log_time for m in msgs] == [t.stamp for t in ticks]  # exact, in order
        assert all(m.publish_time == m.log_time for m in msgs)
        assert [m.sequence for m in msgs] == list(range(len(ticks)))
    for topic, (name, enc, schema) in rd.channels.items():
        assert (name, schema) == schemas.CHANNELS[topic] and enc == "jsonschema/json"
        for _, d in rd.messages[topic]:
            jsonschema.Draft202012Validator(schema).validate(d)

    md = rd.metadata["reflexd"]
    assert md["config"] == CONFIG and md["skill_sha256"] == "ab12"
    assert md["format"] == "1" and md["kind"] == "run" and md["part"] == "0"
    assert {"reflexd", "python", "numpy", "mcap", "zstandard"} <= set(md)
    assert rd.metadata["reflexd.end"]["reason"] == "close"
    att = rd.attachments["skill.json"]
    assert att.data == SKILL and att.media_type == "application/json"
    assert att.log_time == T0_NS
    s = summary_of(path)
    assert s is not None and s.statistics.message_count == 5 * len(ticks)


def test_non_finite_floats_are_written_as_null(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    log = start(path)
    nan, inf = float("nan"), float("inf")
    log.log_command(5, [nan, 1.5, -inf], [inf, -inf, 0.0], [0.0] * 3, [1.0] * 3, [2.0] * 3,
                    [True, False, True], 4)
    log.log_reference(5, [inf, 1e308, -inf], [0.0] * 3, [0.0] * 3, [0.0] * 3, nan)
    log.log_stiffness(5, nan, 0.25, StiffnessSource.SAFE)
    log.flush_tick()
    log.close()
    rd = read_log(path)
    (_, c), = rd.messages["/arm/command"]
    assert c["tau_nm"] == [None, 1.5, None] and c["tau_unclamped_nm"] == [None, None, 0.0]
    assert c["supervisor_state"] == "FAULT" and c["saturated"] == [True, False, True]
    (_, r), = rd.messages["/reference"]
    assert r["p_board_m"] == [None, 1e308, None] and r["stiffness"] is None
    (_, s), = rd.messages["/emg/stiffness"]
    assert s == {"stamp": {"sec": 0, "nsec": 5}, "stiffness": None, "activation": 0.25,
                 "source": "safe"}


def test_emg_batches_round_trip_and_carry_lost_samples(tmp_path: Path) -> None:
    path = tmp_path / "emg.mcap"
    rng = np.random.default_rng(3)
    batches = []
    for i in range(20):
        st = T0_NS + i * 10_000_000 + np.array([0, 5_000_000], dtype=np.int64)
        sm = rng.integers(-128, 128, size=(2, 8)).astype(np.int8)
        batches.append(EmgBatch(st, sm, lost=i % 3))
    batches[0].samples[0, 0], batches[0].samples[1, 7] = -128, 127
    log = start(path)
    for i, b in enumerate(batches):
        if i == 5:
            log.log_emg(EmgBatch(np.zeros(0, dtype=np.int64), np.zeros((0, 8), np.int8), lost=7))
        log.log_emg(b)
        log.flush_tick()
    log.close()
    msgs = read_log(path).messages["/emg/raw"]
    assert len(msgs) == len(batches)
    schema = schemas.CHANNELS["/emg/raw"][1]
    for i, ((m, d), b) in enumerate(zip(msgs, batches, strict=True)):
        jsonschema.Draft202012Validator(schema).validate(d)
        assert m.log_time == int(b.stamp_ns[0])
        assert [schemas.stamp_from_json(x) for x in d["stamps"]] == b.stamp_ns.tolist()
        assert d["samples"] == b.samples.reshape(-1).tolist()
        assert d["lost"] == b.lost + (7 if i == 5 else 0)


def test_events_round_trip_strings(tmp_path: Path) -> None:
    path = tmp_path / "ev.mcap"
    odd = 'quote " backslash \\ newline \n tab \t nul \x00 é ☃ 𝄞'
    long = "x" * 70_000
    log = start(path)
    log.log_event(T0_NS, "transition", from_state="ARMED", to_state="RUNNING",
                  reason="operator start", detail={"source": "socket", "client": "7"})
    log.log_event(T0_NS + 1, odd, reason=odd, detail={odd: odd, "n": 3})  # type: ignore[dict-item]
    log.log_event(T0_NS + 2, "trip", reason=long)
    log.log_event(T0_NS + 3, "")
    log.flush_tick()
    log.close()
    msgs = read_log(path).messages["/events"]
    schema = schemas.CHANNELS["/events"][1]
    for _, d in msgs:
        jsonschema.Draft202012Validator(schema).validate(d)
    assert [m.log_time for m, _ in msgs] == [T0_NS, T0_NS + 1, T0_NS + 2, T0_NS + 3]
    assert msgs[0][1] == {"stamp": stamp_json(T0_NS), "kind": "transition",
                          "from_state": "ARMED", "to_state": "RUNNING",
                          "reason": "operator start",
                          "detail": {"source": "socket", "client": "7"}}
    d = msgs[1][1]
    assert d["kind"] == odd and d["reason"] == odd and d["detail"] == {odd: odd, "n": "3"}
    assert d["from_state"] == "" and d["to_state"] == ""
    assert msgs[2][1]["reason"] == "x" * MAX_EVENT_STR  # long strings are cut
    assert msgs[3][1]["kind"] == "" and msgs[3][1]["detail"] == {}


def test_invalid_records_are_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    log = start(path)
    log.log_stiffness(-1, 0.5, 0.5, StiffnessSource.EMG)  # MCAP times are unsigned
    log.log_stiffness(10, 0.5, 0.5, 9)  # no such source
    log.log_stiffness(11, 0.5, 0.5, StiffnessSource.SKILL)
    log.log_command(12, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3, [False] * 3, 200)
    log.flush_tick()
    summary = log.close()
    assert summary is not None and summary.invalid_records == 2
    rd = read_log(path)
    assert [d["source"] for _, d in rd.messages["/emg/stiffness"]] == ["skill"]
    assert rd.messages["/arm/command"][0][1]["supervisor_state"] == "UNKNOWN_200"
    assert rd.metadata["reflexd.end"]["invalid_records"] == "2"


def test_an_open_chunk_is_closed_after_flush_interval(tmp_path: Path) -> None:
    """Few messages, a big chunk size: the time limit still puts them on disk."""
    path = tmp_path / "slow.mcap"
    ticks = make_ticks(20)
    log = start(path, chunk_bytes=1 << 20, flush_interval_s=0.2)
    log_all(log, ticks)
    wait_until(lambda: len(read_log(path).ticks()) == len(ticks), "the chunk on disk")
    assert not read_log(path).complete  # still open, and readable
    log.close()


def test_forkserver_context(tmp_path: Path) -> None:
    path = tmp_path / "fs.mcap"
    ticks = make_ticks(5)
    log = start(path, context="forkserver")
    log_all(log, ticks)
    summary = log.close()
    assert summary is not None and summary.messages == 25 and read_log(path).complete


# ---------------------------------------------------------------- drops

def test_full_pipe_drops_whole_ticks_and_counts_them(tmp_path: Path) -> None:
    path = tmp_path / "drops.mcap"
    ticks = make_ticks(1000)
    log = start(path, queue_bytes=16384)
    pid = writer_pid(log)
    results = []
    os.kill(pid, signal.SIGSTOP)
    try:
        for t in ticks:
            results.append(log_tick(log, t))  # returns, though nobody reads the pipe
    finally:
        os.kill(pid, signal.SIGCONT)
    assert len(results) == len(ticks)
    assert not all(results) and log.drops > 0
    assert log.drops == 5 * results.count(False)  # whole batches, counted in records
    assert log.bytes_sent <= log.queue_bytes
    summary = log.close()
    assert summary is not None and summary.control_drops == log.drops

    got = read_log(path).ticks()
    kept = [t for t, ok in zip(ticks, results, strict=True) if ok]
    assert sorted(got) == [t.stamp for t in kept]  # exactly the ticks handed off
    drops = 0
    for t, ok in zip(ticks, results, strict=True):
        if ok:
            assert len(got[t.stamp]) == 5  # no tick cut in half
            check_tick(t, got[t.stamp], drops=drops)  # log_drops: the count at that tick
        else:
            drops += 5
    assert summary.messages + log.drops == 5 * len(ticks)


def test_partial_writes_keep_record_boundaries(tmp_path: Path) -> None:
    """Batches of 10 ticks (> PIPE_BUF) into a stopped writer's pipe: some go in
    part; their tails must go first later, and the stream must decode."""
    path = tmp_path / "partial.mcap"
    ticks = make_ticks(1200)
    log = start(path, queue_bytes=16384)
    pid = writer_pid(log)

    def pack(t: Tick) -> None:
        log.log_arm_state(t.stamp, t.q, t.qd, t.g, t.buttons, t.p)
        log.log_command(t.stamp, t.tau, t.tau_u, t.tau_hat, t.kimp, t.r, t.sat, t.state)
        log.log_reference(t.stamp, t.p_ref, t.v_ref, t.a_ref, t.q_ref, t.x_ref)
        log.log_stiffness(t.stamp, t.stiffness, t.activation, t.source)
        log.log_timing(t.stamp, t.k, t.lateness, t.cost, t.overruns)

    sent: list[bool] = []
    os.kill(pid, signal.SIGSTOP)
    try:
        for i in range(0, 600, 10):
            for t in ticks[i:i + 10]:
                pack(t)
            sent.append(log.flush_tick())
    finally:
        os.kill(pid, signal.SIGCONT)
    assert log.partial_writes > 0 and log.drops > 0
    for i in range(600, 1200, 10):  # the writer runs again: tails first, then new batches
        for t in ticks[i:i + 10]:
            pack(t)
        sent.append(log.flush_tick())
    summary = log.close()
    assert summary is not None and summary.end_reason == "close"
    assert summary.invalid_records == 0
    got = read_log(path).ticks()
    expected = [t for j, ok in enumerate(sent) if ok for t in ticks[10 * j:10 * j + 10]]
    assert sorted(got) == [t.stamp for t in expected]
    for t in expected:
        check_tick(t, got[t.stamp], drops=None)
    assert summary.messages + log.drops == 5 * len(ticks)


def test_batch_buffer_overflow_drops_records(tmp_path: Path) -> None:
    path = tmp_path / "overflow.mcap"
    ticks = make_ticks(40)
    log = start(path, batch_bytes=4096)
    sizes = [ARM_STATE.size, COMMAND.size, REFERENCE.size, STIFFNESS.size, TIMING.size]
    fill, kept = 0, 0
    for t in ticks:  # no flush: the buffer fills
        log.log_arm_state(t.stamp, t.q, t.qd, t.g, t.buttons, t.p)
        log.log_command(t.stamp, t.tau, t.tau_u, t.tau_hat, t.kimp, t.r, t.sat, t.state)
        log.log_reference(t.stamp, t.p_ref, t.v_ref, t.a_ref, t.q_ref, t.x_ref)
        log.log_stiffness(t.stamp, t.stiffness, t.activation, t.source)
        log.log_timing(t.stamp, t.k, t.lateness, t.cost, t.overruns)
        for size in sizes:
            if fill + size <= 4096:
                fill += size
                kept += 1
    assert log.drops == 5 * len(ticks) - kept > 0
    assert log.flush_tick()
    summary = log.close()
    assert summary is not None and summary.messages == kept


def test_block_when_full_loses_nothing(tmp_path: Path) -> None:
    """A loop far faster than the writer, with a small pipe: lockstep mode waits."""
    path = tmp_path / "lockstep.mcap"
    ticks = make_ticks(3000)
    log = start(path, queue_bytes=16384, block_when_full=True)
    log_all(log, ticks)
    summary = log.close(timeout_s=30)
    assert log.drops == 0 and summary is not None and summary.messages == 5 * len(ticks)
    got = read_log(path).ticks()
    assert sorted(got) == [t.stamp for t in ticks]
    check_tick(ticks[-1], got[ticks[-1].stamp])


# ---------------------------------------------------------------- crashes and signals

def test_kill9_of_the_writer_leaves_a_readable_prefix(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    ticks = make_ticks(3000)
    log = start(path, chunk_bytes=16 * 1024)
    sent = [t for t in ticks if log_tick(log, t)]  # a full pipe may drop some
    wait_until(lambda: path.stat().st_size > 200_000, "a few chunks on disk")
    drops = log.drops
    pid = writer_pid(log)
    os.kill(pid, signal.SIGKILL)
    wait_until(lambda: pid_gone(pid), "the writer to die")
    assert not log_tick(log, ticks[0])  # EPIPE: dropped, not raised, not blocked
    assert log.drops == drops + 5 and not log.writer_alive()
    assert log.writer_exitcode == -signal.SIGKILL
    assert log.close() is None

    rd = read_log(path)
    assert not rd.complete and summary_of(path) is None
    assert rd.metadata["reflexd"]["config"] == CONFIG and "skill.json" in rd.attachments
    got = rd.ticks()
    n = len(got)
    assert n > 0
    for topic in TICK_TOPICS:  # every channel: exactly the first messages logged, in order
        stamps = [m.log_time for m, _ in rd.messages[topic]]
        assert stamps == [t.stamp for t in sent[:len(stamps)]]
    for t in sent:
        if t.stamp in got and len(got[t.stamp]) == 5:
            check_tick(t, got[t.stamp], drops=None)


_CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from pathlib import Path
    from test_logger import make_ticks, log_tick, start

    if __name__ == "__main__":
        log = start(Path({path!r}))
        for t in make_ticks({n}):
            assert log_tick(log, t)
        print(log.writer_pid, flush=True)
        time.sleep(60)  # killed long before
""")


def test_kill9_of_the_daemon_side_lets_the_writer_finish_the_file(tmp_path: Path) -> None:
    path = tmp_path / "orphan.mcap"
    n = 500
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(tests=str(Path(__file__).parent), path=str(path), n=n))
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    child = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, env=env,
                             text=True)
    writer_pid = None
    try:
        assert child.stdout is not None
        line = child.stdout.readline()
        assert line.strip().isdigit(), f"child said {line!r}"
        writer_pid = int(line)
        child.kill()  # SIGKILL: no close(), no atexit, no end marker
        child.wait()
        wait_until(lambda: pid_gone(writer_pid), "the writer to finish and exit")
    finally:
        if child.poll() is None:
            child.kill()
        if writer_pid is not None and not pid_gone(writer_pid):
            os.kill(writer_pid, signal.SIGKILL)
    rd = read_finished_log(path, make_ticks(n))  # everything that was in the pipe
    end = rd.metadata["reflexd.end"]
    assert end["reason"] == "eof" and "control_drops" not in end


def test_sigterm_to_the_writer_finishes_the_file_cleanly(tmp_path: Path) -> None:
    path = tmp_path / "term.mcap"
    ticks = make_ticks(400)
    log = start(path)
    pid = writer_pid(log)
    os.kill(pid, signal.SIGSTOP)  # so that the ticks are still in the pipe at SIGTERM
    try:
        log_all(log, ticks)
        os.kill(pid, signal.SIGTERM)
    finally:
        os.kill(pid, signal.SIGCONT)
    wait_until(lambda: not log.writer_alive(), "the writer to exit")
    assert log.writer_exitcode == 0
    summary = log.close()
    assert summary is not None and summary.end_reason == "sigterm"
    rd = read_finished_log(path, ticks)  # the pipe was read before finishing
    assert rd.metadata["reflexd.end"]["reason"] == "sigterm"


def test_sigint_does_not_stop_the_writer(tmp_path: Path) -> None:
    """Ctrl-C reaches the whole process group; the daemon, not the writer, decides."""
    path = tmp_path / "int.mcap"
    ticks = make_ticks(10)
    log = start(path)
    pid = writer_pid(log)
    os.kill(pid, signal.SIGINT)
    log_all(log, ticks)
    summary = log.close()
    assert summary is not None and summary.end_reason == "close" and summary.messages == 50


# ---------------------------------------------------------------- rotation

def test_rotation_by_size_makes_complete_files_that_add_up(tmp_path: Path) -> None:
    path = tmp_path / "rot.mcap"
    ticks = make_ticks(2000)
    log = start(path, rotate_bytes=60_000, chunk_bytes=8 * 1024)
    log_all(log, ticks)
    summary = log.close()
    assert summary is not None
    files = log.files()
    assert [str(f) for f in files] == list(summary.files)
    assert len(files) >= 3
    assert files[1].name == "rot_0001.mcap" and files[2].name == "rot_0002.mcap"
    merged: dict[str, list[int]] = defaultdict(list)
    for i, f in enumerate(files):
        rd = read_log(f)
        assert rd.complete and summary_of(f) is not None
        assert rd.metadata["reflexd"]["part"] == str(i)
        assert rd.metadata["reflexd"]["config"] == CONFIG
        assert rd.attachments["skill.json"].data == SKILL
        end = rd.metadata["reflexd.end"]
        if i < len(files) - 1:
            assert end["reason"] == "rotated" and end["next_file"] == files[i + 1].name
            assert f.stat().st_size >= 60_000
        else:
            assert end["reason"] == "close"
        per_file = {topic: [m.log_time for m, _ in rd.messages[topic]] for topic in TICK_TOPICS}
        assert all(v == per_file["/arm/state"] for v in per_file.values())  # ticks stay whole
        for topic, stamps in per_file.items():
            merged[topic] += stamps
        for ns, msgs in rd.ticks().items():
            check_tick(ticks[(ns - T0_NS) // PERIOD_NS], msgs)
    for topic in TICK_TOPICS:
        assert merged[topic] == [t.stamp for t in ticks]


def test_rotation_by_duration_splits_on_log_time(tmp_path: Path) -> None:
    path = tmp_path / "dur.mcap"
    ticks = make_ticks(350)
    log = start(path, rotate_s=0.1)
    log_all(log, ticks)
    log.close()
    files = log.files()
    assert len(files) == 4
    for i, f in enumerate(files):
        rd = read_log(f)
        assert rd.complete
        want = [t.stamp for t in ticks[100 * i:100 * (i + 1)]]
        for topic in TICK_TOPICS:
            assert [m.log_time for m, _ in rd.messages[topic]] == want


# ---------------------------------------------------------------- lifecycle and errors

def test_start_refuses_bad_arguments_and_existing_logs(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with pytest.raises(ValueError, match="strings"):
        Logger.start(path, CONFIG, {"a": 1}, {})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="filled by the logger"):
        Logger.start(path, CONFIG, {"config": "mine"}, {})
    with pytest.raises(ValueError, match="fork"):
        Logger.start(path, CONFIG, {}, {}, context="fork")
    with pytest.raises(ValueError, match="rotate_bytes"):
        Logger.start(path, CONFIG, {}, {}, rotate_bytes=0)
    with pytest.raises(FileNotFoundError):  # raised by the writer, re-raised here
        Logger.start(tmp_path / "no" / "such" / "dir.mcap", CONFIG, {}, {})
    path.write_bytes(b"old")
    (tmp_path / "x_0003.mcap").write_bytes(b"old part")
    with pytest.raises(FileExistsError):
        Logger.start(path, CONFIG, {}, {})
    path.unlink()
    with pytest.raises(FileExistsError):  # a stale part would mix into this log
        Logger.start(path, CONFIG, {}, {})
    path.write_bytes(b"old")
    with Logger.start(path, CONFIG, {}, {}, overwrite=True) as log:
        log.log_timing(1, 0, 0, 0, 0)
        log.flush_tick()
    assert not (tmp_path / "x_0003.mcap").exists()
    assert read_log(path).complete


def test_close_is_idempotent_and_the_tick_path_refuses_a_closed_logger(tmp_path: Path) -> None:
    log = start(tmp_path / "c.mcap")
    log_tick(log, make_ticks(1)[0])
    first = log.close()
    assert first is not None and log.close() is first and log.summary is first
    assert not log.writer_alive() and log.writer_exitcode == 0
    with pytest.raises(RuntimeError, match="closed"):
        log.flush_tick()


def test_a_script_without_a_main_guard_can_log(tmp_path: Path) -> None:
    # the default writer is a fresh interpreter that never imports the caller's
    # main module: a plain script runs once, and its log is complete
    script = tmp_path / "plain.py"
    log_path = tmp_path / "plain.mcap"
    script.write_text(textwrap.dedent(f"""
        print("once", flush=True)
        from reflexd.daemon.runlog.logger import Logger
        log = Logger.start({str(log_path)!r}, "", {{}}, {{}})
        log.log_event(1, "warning", reason="from a plain script")
        log.flush_tick()
        print(log.close() is not None, flush=True)
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["once", "True"]
    with open(log_path, "rb") as f:
        msgs = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/events"])]
    assert [m["reason"] for m in msgs] == ["from a plain script"]


def test_the_spawn_context_is_still_available(tmp_path: Path) -> None:
    log = Logger.start(tmp_path / "s.mcap", CONFIG, {}, {}, context="spawn")
    log.log_event(1, "warning", reason="spawned")
    log.flush_tick()
    assert log.close() is not None

"""Logger.put, the tick's log hand-off, against the per-record ``log_*`` calls it replaces.

put packs the five fixed records of a tick with one ``pack_into``; the bytes it hands
to the pipe must be exactly those of the ``log_*`` calls in put's documented order
(EMG, arm state, command, reference, stiffness, events, timing), with the same drop
counts, for ordinary ticks, ticks with EMG and events, a batch buffer too full for the
five, values that are not numpy arrays, and a value that cannot be packed. The loggers
here write to a bare pipe (no writer process): the test reads the byte stream itself.
"""

from __future__ import annotations

import fcntl
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from reflexd.daemon.loop.tick import TickRecord
from reflexd.daemon.runlog.logger import Logger
from reflexd.daemon.runlog.records import StiffnessSource
from reflexd.daemon.safety.types import Event, EventKind, State
from reflexd.drivers.types import ArmState, EmgBatch

T0_NS = 1_712_345_678_901_234_567


class _NoProc:
    """Stands in for the writer process (Logger only logs its pid here)."""

    pid = 0
    exitcode = None


def bare_logger(batch_bytes: int = 64 * 1024) -> tuple[Logger, int]:
    """A Logger on a bare non-blocking pipe, and the pipe's read end."""
    rfd, wfd = os.pipe()
    fcntl.fcntl(wfd, fcntl.F_SETPIPE_SZ, 1 << 20)
    os.set_blocking(wfd, False)
    os.set_blocking(rfd, False)
    log = Logger(_NoProc(), wfd, None, Path("unused.mcap"), 1 << 20, batch_bytes, False)  # type: ignore[arg-type]
    return log, rfd


def drain(rfd: int) -> bytes:
    out = b""
    while True:
        try:
            chunk = os.read(rfd, 1 << 20)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def reference_put(log: Logger, tick: TickRecord) -> bool:
    """put as the per-record calls (its documented order)."""
    now = tick.stamp_ns
    if tick.emg is not None and len(tick.emg):
        log.log_emg(tick.emg)
    s = tick.state
    log.log_arm_state(now, s.q_rad, s.qd_rad_s, s.gimbal_rad, s.buttons, s.p_board_tool_m)
    t = tick.terms
    log.log_command(now, tick.tau_nm, t.tau_unclamped_nm, t.tau_e_hat_nm, t.k_imp_nm_s_rad, t.r_rad_s,
                    t.saturated, list(State).index(tick.supervisor_state))
    ref = tick.reference
    log.log_reference(now, ref[0], ref[1], ref[2], tick.q_ref_rad, tick.stiffness)
    log.log_stiffness(now, tick.stiffness, tick.activation, tick.source)
    if tick.events:
        log.log_events(tick.events)
    log.log_timing(now, tick.k, tick.lateness_ns, tick.cost_ns, tick.missed)
    return log.flush_tick()


def random_ticks(n: int, seed: int = 3) -> list[TickRecord]:
    """``n`` filled records (fresh objects), with awkward floats, EMG batches and events."""
    rng = np.random.default_rng(seed)

    def v3() -> np.ndarray:
        return rng.normal(size=3) * 10.0 ** rng.integers(-6, 4, size=3)

    out = []
    for k in range(n):
        rec = TickRecord()
        now = T0_NS + k * 1_000_000
        rec.k, rec.stamp_ns, rec.lateness_ns, rec.missed = k, now, int(rng.integers(-5000, 10**6)), k // 7
        rec.cost_ns, rec.write_ns = int(rng.integers(0, 10**6)), 1
        q = v3()
        if k == 2:
            q[:] = (-0.0, 5e-324, 1.7976931348623157e308)
        if k == 4:
            q[1] = np.nan
        rec.state = ArmState.trusted(now - 5, q, v3(), v3(), int(rng.integers(0, 4)), v3())
        rec.reference[:] = rng.normal(size=(3, 3))
        rec.q_ref_rad[:] = v3()
        rec.stiffness = 1.0 / 3.0 if k == 2 else float(rng.random())
        rec.activation = float(rng.random())
        rec.source = StiffnessSource(int(rng.integers(0, 3)))
        for name in ("tau_unclamped_nm", "tau_e_hat_nm", "k_imp_nm_s_rad", "r_rad_s"):
            getattr(rec.terms, name)[:] = v3()
        rec.terms.saturated[:] = rng.random(3) < 0.5
        rec.tau_nm[:] = v3()
        rec.supervisor_state = list(State)[int(rng.integers(0, len(State)))]
        if k % 3 == 1:
            m = int(rng.integers(1, 6))
            rec.emg = EmgBatch(now - np.arange(m, dtype=np.int64)[::-1] * 5_000_000,
                               rng.integers(-128, 128, size=(m, 8), dtype=np.int8), lost=k % 2)
        if k % 4 == 3:
            rec.events = [Event(now, EventKind.WARNING, State.RUNNING, State.RUNNING, f"tick {k}",
                                {"check": "test", "k": k})]
        out.append(rec)
    return out


def test_put_hands_off_the_bytes_of_the_per_record_calls() -> None:
    fused, rf = bare_logger()
    plain, rp = bare_logger()
    # drops earlier in the run: /loop/timing carries the count
    fused._drops = plain._drops = 7
    try:
        for rec in random_ticks(60):
            assert fused.put(rec) and reference_put(plain, rec)
            a, b = drain(rf), drain(rp)
            assert a == b and len(a) > 0, rec.k
            assert fused._stamp == plain._stamp == rec.stamp_ns
        assert (fused.drops, fused.records_sent, fused.bytes_sent) == (
            plain.drops, plain.records_sent, plain.bytes_sent)
        assert fused.drops == 7
    finally:
        for fd in (rf, rp, fused._fd, plain._fd):
            os.close(fd)


def test_a_batch_too_full_for_the_five_records_drops_as_the_per_record_calls() -> None:
    # 4096 bytes: an EMG batch of 230 samples (3705 bytes) leaves room for some of the
    # five fixed records (454 bytes) but not all: put takes the per-record path
    rec = random_ticks(1)[0]
    n = 230
    rec.emg = EmgBatch(T0_NS + np.arange(n, dtype=np.int64) * 5_000_000,
                       np.zeros((n, 8), dtype=np.int8))
    rec.events = [Event(rec.stamp_ns, EventKind.TRANSITION, State.RUNNING, State.FAULT, "trip",
                        {"check": "t"})]
    fused, rf = bare_logger(4096)
    plain, rp = bare_logger(4096)
    try:
        fused.put(rec)
        reference_put(plain, rec)
        assert drain(rf) == drain(rp)
        assert fused.drops == plain.drops > 0
        assert fused.records_sent == plain.records_sent
    finally:
        for fd in (rf, rp, fused._fd, plain._fd):
            os.close(fd)


def test_values_that_are_not_arrays_take_the_per_record_path() -> None:
    rec = random_ticks(1)[0]
    s = rec.state
    rec.state = ArmState.trusted(s.stamp_ns, list(s.q_rad.tolist()), tuple(s.qd_rad_s.tolist()), s.gimbal_rad,
                                 s.buttons, list(s.p_board_tool_m.tolist()))
    fused, rf = bare_logger()
    plain, rp = bare_logger()
    try:
        assert fused.put(rec) and reference_put(plain, rec)
        assert drain(rf) == drain(rp)
    finally:
        for fd in (rf, rp, fused._fd, plain._fd):
            os.close(fd)


def test_a_value_that_does_not_pack_raises_as_before() -> None:
    rec = random_ticks(1)[0]
    rec.k = 1 << 70  # beyond i64: /loop/timing cannot hold it
    fused, rf = bare_logger()
    plain, rp = bare_logger()
    try:
        with pytest.raises(struct.error):
            fused.put(rec)
        with pytest.raises(struct.error):
            reference_put(plain, rec)
        # the four records before /loop/timing were packed, as by the per-record calls
        assert fused._n == plain._n > 0 and fused._nrec == plain._nrec == 4
        assert bytes(fused._view[:fused._n]) == bytes(plain._view[:plain._n])
    finally:
        for fd in (rf, rp, fused._fd, plain._fd):
            os.close(fd)

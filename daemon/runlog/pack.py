"""The control side's tick path: pack records into a batch buffer, hand the batch to the pipe.

:class:`TickPath` holds the :class:`~reflexd.daemon.runlog.logger.Logger` methods the
control thread calls every tick: the ``log_*`` methods, each packing one
record of :mod:`reflexd.daemon.runlog.records` into the batch buffer, and
:meth:`~TickPath.flush_tick`, the non-blocking hand-off of the batch to the
writer's pipe. Logger inherits them; the writer's lifecycle, liveness and the
logger's state are in :mod:`reflexd.daemon.runlog.logger`.

Hand-off and drops. The pipe is the bounded queue (``queue_bytes``, raised
with ``F_SETPIPE_SZ``); its write end is non-blocking, so the tick path never
waits. A batch is written whole or not at all: a write that finds no room
(``EAGAIN``) drops the whole batch, counted in :attr:`Logger.drops` (records,
not batches). A batch larger than ``PIPE_BUF`` (4 KiB; a normal tick is about
450 bytes, so only ticks with EMG or events, or several ticks flushed at once)
can be written in part: the unwritten tail is kept and written first on the
next flush, before anything else, so the byte stream never loses a record
boundary; while that tail cannot be completed, new batches are dropped (and
counted) instead of queued, so the kept tail never grows beyond one batch.
A record that does not fit in the batch buffer (``batch_bytes``) is dropped and
counted at once.

Events and attachments never take that drop path. :meth:`TickPath.log_event`
(the supervisor's transitions and trips among them) and ``Logger.attach`` queue
their record on its own; every flush writes the queue first, oldest first, and
keeps what the pipe does not take for the next flush (a record taken in part
leaves its tail to be completed first, as a batch's). While the queue waits,
the tick's batch is dropped instead, so the pipe's room goes to the events
first. Only a queue grown past :data:`RELIABLE_QUEUE_BYTES` (a writer stalled
for a very long time) drops a new event, counted; :meth:`Logger.close` hands
off what is still queued.
"""

from __future__ import annotations

import os
import struct
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from reflexd.daemon.runlog.records import (
    ARM_STATE,
    ATTACHMENT_HEAD,
    COMMAND,
    EMG_HEAD,
    END,
    EVENT_HEAD,
    GRIPPER,
    HEADER,
    K_ARM_STATE,
    K_ATTACHMENT,
    K_COMMAND,
    K_EMG,
    K_END,
    K_EVENT,
    K_GRIPPER,
    K_REFERENCE,
    K_SIM_OBJECT,
    K_STIFFNESS,
    K_TIMING,
    MAX_EVENT_STR,
    REFERENCE,
    SIM_OBJECT,
    STIFFNESS,
    STR_LEN,
    TICK,
    TIMING,
)
from reflexd.daemon.safety.types import Event, State
from reflexd.drivers.types import EmgBatch

if TYPE_CHECKING:
    from reflexd.daemon.loop.tick import TickRecord

__all__ = ["RELIABLE_QUEUE_BYTES", "TickPath"]

#: Most bytes of events and attachments queued for the writer at once (module docstring).
RELIABLE_QUEUE_BYTES = 32 << 20

# the supervisor state's code in /arm/command (its position in State, as SUPERVISOR_STATE_NAMES lists it)
_STATE_CODE = {s: i for i, s in enumerate(State)}

_ARM_LEN = ARM_STATE.size - HEADER.size
_COMMAND_LEN = COMMAND.size - HEADER.size
_REFERENCE_LEN = REFERENCE.size - HEADER.size
_STIFFNESS_LEN = STIFFNESS.size - HEADER.size
_TIMING_LEN = TIMING.size - HEADER.size
_END_LEN = END.size - HEADER.size
_GRIPPER_LEN = GRIPPER.size - HEADER.size
_SIM_OBJECT_LEN = SIM_OBJECT.size - HEADER.size
_MAX_U32 = 0xFFFFFFFF

#: The five fixed records of a tick (``/arm/state``, ``/arm/command``, ``/reference``,
#: ``/emg/stiffness``, ``/loop/timing``) as one struct, so one ``pack_into`` writes
#: exactly the bytes of the five ``log_*`` calls (:data:`~reflexd.daemon.runlog.records.TICK`).
_TICK = TICK
_TICK_RECORDS = 5


def _floats(*vectors: Sequence[float] | Sequence[bool]) -> list:
    """The vectors' elements in one flat list (one ``tolist()`` per numpy array is
    cheaper than reading its elements one by one)."""
    out: list = []
    for v in vectors:
        out += v.tolist() if hasattr(v, "tolist") else v
    return out


class TickPath:
    """The tick path of :class:`~reflexd.daemon.runlog.logger.Logger` (a mixin: it has no
    state of its own; Logger's ``__slots__`` and ``__init__`` provide the batch
    buffer, the pipe and the counters annotated below, and Logger provides
    ``_write_all`` and ``_mark_dead``).

    Every ``log_*`` method packs one record into the batch buffer: it never
    blocks and does no I/O; a record that does not fit is dropped and counted.
    Vectors are (3,) sequences of floats (numpy arrays as the law produces
    them), packed as float64, so values arrive bit-exact; stamps are integer
    ns >= 0 (a negative stamp is skipped by the writer and counted as invalid).
    They raise only ``struct.error`` for values that are not numbers or out of
    range (a caller bug) -- and then pack nothing.

    :meth:`flush_tick`, once per tick, hands the batch to the writer.
    """

    __slots__ = ()

    _fd: int
    _buf: bytearray
    _view: memoryview
    _cap: int
    _n: int
    _nrec: int
    _rem_view: memoryview
    _rem_own: memoryview
    _rem_off: int
    _rem_len: int
    _reliable: deque[bytes | bytearray]
    _reliable_bytes: int
    _reliable_cap: int
    _stamp: int
    _drops: int
    _bytes_sent: int
    _records_sent: int
    _partial_writes: int
    _emg_lost: int
    _dead: bool
    _block: bool

    if TYPE_CHECKING:
        def _write_all(self, data: bytes | memoryview, deadline: float | None) -> bool: ...
        def _mark_dead(self, why: str) -> None: ...

    # ------------------------------------------------------------ the tick path

    def put(self, tick: TickRecord) -> bool:
        """Pack one tick's records and hand them to the writer (:meth:`flush_tick`).

        In this order: the EMG batch the tick received (when it holds samples),
        ``/arm/state`` (stamped with the tick's time), ``/arm/command``,
        ``/reference``, ``/emg/stiffness``, the supervisor's events, then
        ``/loop/timing``. Never blocks (but for ``block_when_full``); returns what
        :meth:`flush_tick` returns.

        The five fixed records are packed by one ``pack_into`` of :data:`_TICK` (about
        half the cost of the five ``log_*`` calls, ``benchmarks/logwriter.py``) and are
        byte for byte what those calls pack. The events are queued first: they go on the reliable queue, not
        in the batch, so the byte stream is the same, and ``log_drops`` in
        ``/loop/timing`` still counts an event the queue refused. When the five do
        not all fit in the batch, or a value does not pack (a caller bug), the
        records are packed one by one as the ``log_*`` methods do, with the same
        drops and the same ``struct.error``.
        """
        emg = tick.emg
        if emg is not None and len(emg):
            self.log_emg(emg)
        if tick.events:
            self.log_events(tick.events)
        off = self._n
        end = off + _TICK.size
        if end > self._cap:
            self._put_records(tick)
            return self.flush_tick()
        now = tick.stamp_ns
        s = tick.state
        t = tick.terms
        x = tick.stiffness
        try:
            _TICK.pack_into(
                self._buf, off,
                K_ARM_STATE, _ARM_LEN, now, *s.q_rad.tolist(), *s.qd_rad_s.tolist(), *s.gimbal_rad.tolist(),
                s.buttons, *s.p_board_tool_m.tolist(),
                K_COMMAND, _COMMAND_LEN, now, *tick.tau_nm.tolist(), *t.tau_unclamped_nm.tolist(),
                *t.tau_e_hat_nm.tolist(), *t.k_imp_nm_s_rad.tolist(), *t.r_rad_s.tolist(),
                *t.saturated.tolist(), _STATE_CODE[tick.supervisor_state],
                K_REFERENCE, _REFERENCE_LEN, now, *tick.reference.ravel().tolist(), *tick.q_ref_rad.tolist(),
                x,
                K_STIFFNESS, _STIFFNESS_LEN, now, x, tick.activation, tick.source,
                K_TIMING, _TIMING_LEN, now, tick.k, tick.lateness_ns, tick.cost_ns, tick.missed, self._drops)
        except (AttributeError, TypeError, ValueError, struct.error):
            # not (3,) float arrays, or a value out of range: the per-record path packs what
            # it can and raises what it raised before
            self._put_records(tick)
            return self.flush_tick()
        self._stamp = now
        self._n = end
        self._nrec += _TICK_RECORDS
        return self.flush_tick()

    def _put_records(self, tick: TickRecord) -> None:
        """:meth:`put`'s five fixed records, one ``log_*`` call each (:meth:`put` has
        packed the EMG batch and queued the events)."""
        now = tick.stamp_ns
        s = tick.state
        self.log_arm_state(now, s.q_rad, s.qd_rad_s, s.gimbal_rad, s.buttons, s.p_board_tool_m)
        t = tick.terms
        self.log_command(now, tick.tau_nm, t.tau_unclamped_nm, t.tau_e_hat_nm, t.k_imp_nm_s_rad, t.r_rad_s,
                         t.saturated, _STATE_CODE[tick.supervisor_state])
        ref = tick.reference
        self.log_reference(now, ref[0], ref[1], ref[2], tick.q_ref_rad, tick.stiffness)
        self.log_stiffness(now, tick.stiffness, tick.activation, tick.source)
        self.log_timing(now, tick.k, tick.lateness_ns, tick.cost_ns, tick.missed)

    def log_events(self, events: Iterable[Event]) -> None:
        """``/events``: the supervisor's events, each with its stamp, kind, states,
        reason and detail (values as strings)."""
        for ev in events:
            d = ev.to_dict()
            self.log_event(ev.stamp_ns, str(d["kind"]), from_state=str(d["from_state"]),
                           to_state=str(d["to_state"]), reason=str(d["reason"]),
                           detail={k: str(v) for k, v in dict(d["detail"]).items()})

    def _pack(self, record: struct.Struct, kind: int, length: int, stamp_ns: int, *values: object) -> None:
        """Pack one fixed-size record, or drop and count it when the batch is full."""
        off = self._n
        end = off + record.size
        if end > self._cap:
            self._drops += 1
            return
        record.pack_into(self._buf, off, kind, length, stamp_ns, *values)
        self._n = end
        self._nrec += 1

    def log_arm_state(self, stamp_ns: int, q_rad: Sequence[float], qd_rad_s: Sequence[float],
                      gimbal_rad: Sequence[float], buttons: int,
                      p_board_tool_m: Sequence[float]) -> None:
        """``/arm/state``: sample time (ns), q (rad), qd (rad/s), gimbal (rad), button
        bitmask, tool position in the board frame (m)."""
        self._pack(ARM_STATE, K_ARM_STATE, _ARM_LEN, stamp_ns, *_floats(q_rad, qd_rad_s, gimbal_rad),
                   buttons, *_floats(p_board_tool_m))

    def log_command(self, stamp_ns: int, tau_nm: Sequence[float],
                    tau_unclamped_nm: Sequence[float], tau_e_hat_nm: Sequence[float],
                    k_imp_nm_s_rad: Sequence[float], r_rad_s: Sequence[float],
                    saturated: Sequence[bool], state: int) -> None:
        """``/arm/command``: torque sent (clamped, N m), unclamped torque (N m), TDE
        estimate (N m), impedance gain (N m s/rad), r (rad/s), per-joint
        saturation flags, supervisor state code (an int or IntEnum, named by
        ``state_names``)."""
        self._pack(COMMAND, K_COMMAND, _COMMAND_LEN, stamp_ns,
                   *_floats(tau_nm, tau_unclamped_nm, tau_e_hat_nm, k_imp_nm_s_rad, r_rad_s, saturated),
                   state)

    def log_reference(self, stamp_ns: int, p_board_m: Sequence[float],
                      v_board_m_s: Sequence[float], a_board_m_s2: Sequence[float],
                      q_rad: Sequence[float], stiffness: float) -> None:
        """``/reference``: tool position (m), velocity (m/s), acceleration (m/s^2) in the
        board frame, joint reference (rad), stiffness factor X^sf (dimensionless)."""
        self._pack(REFERENCE, K_REFERENCE, _REFERENCE_LEN, stamp_ns,
                   *_floats(p_board_m, v_board_m_s, a_board_m_s2, q_rad), stiffness)

    def log_stiffness(self, stamp_ns: int, stiffness: float, activation: float,
                      source: int) -> None:
        """``/emg/stiffness``: stiffness factor X^sf and EMG activation (dimensionless),
        ``source`` a :class:`StiffnessSource` (a code outside it is skipped by the
        writer and counted as invalid)."""
        self._pack(STIFFNESS, K_STIFFNESS, _STIFFNESS_LEN, stamp_ns, stiffness, activation, source)

    def log_timing(self, stamp_ns: int, k: int, lateness_ns: int, tick_cost_ns: int,
                   overruns: int) -> None:
        """``/loop/timing``: tick index, lateness (ns), tick cost (ns), overruns so far;
        ``log_drops`` is this logger's :attr:`drops` at the call."""
        self._stamp = stamp_ns
        self._pack(TIMING, K_TIMING, _TIMING_LEN, stamp_ns, k, lateness_ns, tick_cost_ns, overruns,
                   self._drops)

    def log_gripper(self, stamp_ns: int, position_rad: float, current_a: float, moving: bool,
                    hardware_error: int, phase: int, tick: int = -1, applied: int = 0,
                    command: tuple[float, float] = (float("nan"), float("nan")),
                    link_error: bool = False) -> None:
        """``/gripper/state``: jaw position (rad), current (A), moving, hardware error bits
        (0..255), the pick-and-place phase's code (:data:`~.records.PICK_PLACE_PHASES`);
        the ticks run at the poll (-1: not given), the sequence number of the last command
        the link sent before the reading, that command (rad, A; NaN before the first) and
        whether the link reported an error (what a replay feeds back)."""
        self._pack(GRIPPER, K_GRIPPER, _GRIPPER_LEN, stamp_ns, position_rad, current_a, bool(moving),
                   hardware_error & 0xFF, phase, tick, applied, command[0], command[1], bool(link_error))

    def log_sim_object(self, stamp_ns: int, p_board_m: Sequence[float], quat_board_xyzw: Sequence[float],
                       held: bool) -> None:
        """``/sim/object``: the simulated object's centre (board frame, m), orientation
        quaternion (x, y, z, w) and whether the gripper holds it."""
        self._pack(SIM_OBJECT, K_SIM_OBJECT, _SIM_OBJECT_LEN, stamp_ns, *_floats(p_board_m, quat_board_xyzw),
                   bool(held))

    def log_emg(self, batch: EmgBatch) -> None:
        """``/emg/raw``: one batch as the armband delivered it (log time = first sample).

        An empty batch writes nothing; its ``lost`` count is carried into the next
        batch written.
        """
        n = len(batch)
        if n == 0:
            self._emg_lost += int(batch.lost)
            return
        length = EMG_HEAD.size - HEADER.size + 16 * n
        off = self._n
        end = off + HEADER.size + length
        if end > self._cap:
            self._drops += 1
            return
        stamps = np.ascontiguousarray(batch.stamp_ns, dtype="<i8")
        lost = min(int(batch.lost) + self._emg_lost, _MAX_U32)
        EMG_HEAD.pack_into(self._buf, off, K_EMG, length, int(stamps[0]), n, lost)
        p = off + EMG_HEAD.size
        self._view[p:p + 8 * n] = stamps.tobytes()
        self._view[p + 8 * n:end] = np.ascontiguousarray(batch.samples, dtype=np.int8).tobytes()
        self._emg_lost = 0
        self._n = end
        self._nrec += 1

    def log_event(self, stamp_ns: int, kind: str, *, from_state: str = "", to_state: str = "",
                  reason: str = "", detail: Mapping[str, str] | None = None) -> None:
        """``/events``: a transition, trip or notice, on the reliable path (module
        docstring: never dropped for a full pipe). Strings are sent as UTF-8, each
        cut at ``MAX_EVENT_STR`` (8 KiB) bytes; ``detail`` keys and values are
        converted with ``str``; more than 65535 detail pairs drop the event
        (counted). A rare call: it encodes strings and allocates, still no I/O."""
        parts = [kind, from_state, to_state, reason]
        if detail:
            for key, value in detail.items():
                parts += (str(key), str(value))
        enc = [str(s).encode("utf-8", "replace")[:MAX_EVENT_STR] for s in parts]
        n_detail = (len(enc) - 4) // 2
        if n_detail > 0xFFFF:
            self._drops += 1
            return
        length = EVENT_HEAD.size - HEADER.size + sum(STR_LEN.size + len(b) for b in enc)
        rec = bytearray(HEADER.size + length)
        EVENT_HEAD.pack_into(rec, 0, K_EVENT, length, stamp_ns, n_detail)
        p = EVENT_HEAD.size
        for b in enc:
            STR_LEN.pack_into(rec, p, len(b))
            p += STR_LEN.size
            rec[p:p + len(b)] = b
            p += len(b)
        self._queue_reliable(rec)

    def _queue_attachment(self, stamp_ns: int, name: bytes, data: bytes) -> bool:
        """Queue an attachment record (``Logger.attach`` checks the arguments)."""
        length = ATTACHMENT_HEAD.size - HEADER.size + len(name) + len(data)
        if length > 0xFFFFFFFF:
            self._drops += 1
            return False
        head = ATTACHMENT_HEAD.pack(K_ATTACHMENT, length, stamp_ns, len(name))
        return self._queue_reliable(head + name + data)

    def _queue_reliable(self, rec: bytes | bytearray) -> bool:
        """Queue one record for the reliable path; False (dropped, counted) when the
        writer is gone or the queue is full."""
        if self._dead or self._reliable_bytes + len(rec) > self._reliable_cap:
            self._drops += 1
            return False
        self._reliable.append(rec)
        self._reliable_bytes += len(rec)
        return True

    def _send_reliable(self, fd: int) -> bool:
        """Write the queued records, oldest first; True when none is left. A record the
        pipe takes in part becomes the stream's pending tail. Raises BlockingIOError
        (no room: the record stays queued) and BrokenPipeError as ``os.write``."""
        q = self._reliable
        while q:
            rec = q[0]
            sent = os.write(fd, rec)
            q.popleft()
            self._reliable_bytes -= len(rec)
            self._bytes_sent += sent
            self._records_sent += 1
            if sent < len(rec):
                self._rem_view, self._rem_off, self._rem_len = memoryview(rec), sent, len(rec)
                self._partial_writes += 1
                return False
        return True

    def _send_reliable_blocking(self) -> bool:
        """``block_when_full``: write the whole queue, waiting; False if the writer died."""
        while self._reliable:
            rec = self._reliable.popleft()
            self._reliable_bytes -= len(rec)
            if not self._write_all(rec, None):
                self._drops += 1 + len(self._reliable)
                self._reliable.clear()
                self._reliable_bytes = 0
                return False
            self._bytes_sent += len(rec)
            self._records_sent += 1
        return True

    def _end_record(self, drops: int) -> bytes:
        """The end marker, carrying the control side's total dropped records."""
        return END.pack(K_END, _END_LEN, drops)

    def flush_tick(self) -> bool:
        """Hand the records packed since the last flush to the writer; never blocks.

        One non-blocking ``os.write`` (two when the tail of a partly written batch
        is pending, more when events wait). Queued events and attachments go first
        (module docstring). Returns True when the batch was handed off (or was
        empty), False when it was dropped (counted in :attr:`drops`): no room in
        the pipe, the previous batch's tail or queued events still pending, or
        the writer dead.
        (With ``block_when_full``, for lockstep clocks, it waits for room instead,
        for as long as the writer lives.)

        Raises:
            RuntimeError: the logger is closed (the descriptor may belong to
                something else by now).
        """
        fd = self._fd
        if fd < 0:
            raise RuntimeError("flush_tick() on a closed Logger")
        n, nrec = self._n, self._nrec
        self._n = self._nrec = 0
        if self._dead:
            self._drops += nrec
            return nrec == 0
        if self._block:
            if self._reliable and not self._send_reliable_blocking():
                self._drops += nrec
                return False
            if n:
                # one write when the pipe has room (the common case); _write_all waits for the rest
                try:
                    sent = os.write(fd, self._view[:n])
                except (BlockingIOError, BrokenPipeError):  # _write_all waits, or marks the writer dead
                    sent = 0
                if sent < n and not self._write_all(self._view[sent:n], None):
                    self._drops += nrec
                    return False
            self._bytes_sent += n
            self._records_sent += nrec
            return True
        try:
            if self._rem_len:  # the stream must continue with the tail of the last batch
                sent = os.write(fd, self._rem_view[self._rem_off:self._rem_len])
                self._bytes_sent += sent
                self._rem_off += sent
                if self._rem_off < self._rem_len:
                    self._drops += nrec
                    return nrec == 0
                self._rem_off = self._rem_len = 0
                self._rem_view = self._rem_own
            if self._reliable and not self._send_reliable(fd):
                self._drops += nrec
                return nrec == 0
            if n == 0:
                return True
            sent = os.write(fd, self._view[:n])
        except BlockingIOError:
            self._drops += nrec
            return False
        except BrokenPipeError:
            self._mark_dead("broken pipe")
            self._drops += nrec
            return False
        self._bytes_sent += sent
        self._records_sent += nrec
        if sent < n:  # a batch > PIPE_BUF partly written: keep its tail for next time
            k = n - sent
            self._rem_view[:k] = self._view[sent:n]
            self._rem_len = k
            self._partial_writes += 1
        return True

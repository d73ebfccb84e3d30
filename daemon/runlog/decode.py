"""The writer process's decoding: binary run-log records -> JSON messages for MCAP.

:class:`Encoder` turns one record of :mod:`reflexd.daemon.runlog.records` into
``(topic index, stamp_ns, JSON bytes)``; :data:`TOPICS` are the topics in
channel order (the index of a kind's topic in every file). Used by
:mod:`reflexd.daemon.runlog.writer`, which frames the records and writes the files.

Log times are the records' integer stamps, exact; JSON stamps are
``{sec, nsec}``. Floats are written in their shortest round-trip form
(bit-exact on reading); a non-finite float is written as ``null``. A record with
a negative stamp (MCAP times are unsigned) or an unknown code is counted in
``invalid_records`` and skipped.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from typing import Any

from reflexd.daemon.runlog.records import (
    ARM_STATE,
    COMMAND,
    EMG_HEAD,
    END,
    EVENT_HEAD,
    GRIPPER,
    HEADER,
    K_ARM_STATE,
    K_COMMAND,
    K_EMG,
    K_END,
    K_EVENT,
    K_GRIPPER,
    K_REFERENCE,
    K_SIM_OBJECT,
    K_STIFFNESS,
    K_TIMING,
    PICK_PLACE_PHASES,
    REFERENCE,
    SIM_OBJECT,
    STIFFNESS,
    STR_LEN,
    TICK,
    TIMING,
)
from reflexd.daemon.runlog.schemas import (
    ARM_COMMAND_TOPIC,
    ARM_STATE_TOPIC,
    EMG_RAW_TOPIC,
    EMG_STIFFNESS_TOPIC,
    EVENTS_TOPIC,
    GRIPPER_STATE_TOPIC,
    LOOP_TIMING_TOPIC,
    REFERENCE_TOPIC,
    SIM_OBJECT_TOPIC,
    STIFFNESS_SOURCES,
)
from reflexd.drivers.errors import ProtocolError

__all__ = ["TICK_TOPICS", "TOPICS", "Encoder"]

_FIXED = {K_ARM_STATE: ARM_STATE, K_COMMAND: COMMAND, K_REFERENCE: REFERENCE,
          K_STIFFNESS: STIFFNESS, K_TIMING: TIMING, K_GRIPPER: GRIPPER, K_SIM_OBJECT: SIM_OBJECT,
          K_END: END}

#: Topics in channel order; the index of a kind's topic in every file (the gripper's
#: channels come last: a run without a gripper leaves them empty)
TOPICS = (ARM_STATE_TOPIC, ARM_COMMAND_TOPIC, REFERENCE_TOPIC, EMG_RAW_TOPIC,
          EMG_STIFFNESS_TOPIC, LOOP_TIMING_TOPIC, EVENTS_TOPIC, GRIPPER_STATE_TOPIC, SIM_OBJECT_TOPIC)
_TOPIC_OF = {K_ARM_STATE: 0, K_COMMAND: 1, K_REFERENCE: 2, K_EMG: 3, K_STIFFNESS: 4,
             K_TIMING: 5, K_EVENT: 6, K_GRIPPER: 7, K_SIM_OBJECT: 8}

#: Topic indexes of the five messages of :meth:`Encoder.encode_tick`, in order
TICK_TOPICS = (_TOPIC_OF[K_ARM_STATE], _TOPIC_OF[K_COMMAND], _TOPIC_OF[K_REFERENCE],
               _TOPIC_OF[K_STIFFNESS], _TOPIC_OF[K_TIMING])

_NS_PER_S = 1_000_000_000


# ---------------------------------------------------------------- records -> JSON

def _num(x: float) -> str:
    """A float as JSON: shortest round-trip repr (what json uses), ``null`` if not finite."""
    return repr(x) if math.isfinite(x) else "null"


def _distance(a: Sequence[float], b: Sequence[float]) -> float:
    """|a - b| of two 3-vectors (the tracking error of a tick: the arm state's tool point
    against the reference's), the same expression on both of the writer's paths."""
    d0, d1, d2 = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


def _finite(vals: tuple[Any, ...]) -> bool:
    """True when every number of ``vals`` is finite (one sum; inf - inf and NaN are not 0)."""
    s = sum(vals)
    return s - s == 0.0


_TIME_JSON = '{"sec":%d,"nsec":%d}'
_STAMP = '{"stamp":' + _TIME_JSON + ','

_ARM_JSON = (_STAMP + '"q_rad":[%r,%r,%r],"qd_rad_s":[%r,%r,%r],"gimbal_rad":[%r,%r,%r],'
             '"buttons":%d,"p_board_tool_m":[%r,%r,%r]}')
_COMMAND_JSON = (_STAMP + '"tau_nm":[%r,%r,%r],"tau_unclamped_nm":[%r,%r,%r],'
                 '"tau_e_hat_nm":[%r,%r,%r],"k_imp_nm_s_rad":[%r,%r,%r],"r_rad_s":[%r,%r,%r],'
                 '"saturated":[%s,%s,%s],"supervisor_state":%s}')
_REFERENCE_JSON = (_STAMP + '"p_board_m":[%r,%r,%r],"v_board_m_s":[%r,%r,%r],'
                   '"a_board_m_s2":[%r,%r,%r],"q_rad":[%r,%r,%r],"stiffness":%r,"tracking_error_m":%r}')
_STIFFNESS_JSON = _STAMP + '"stiffness":%r,"activation":%r,"source":%s}'
_TIMING_JSON = (_STAMP + '"k":%d,"lateness_ns":%d,"tick_cost_ns":%d,"overruns":%d,'
                '"log_drops":%d}')
_GRIPPER_JSON = (_STAMP + '"position_rad":%r,"current_a":%r,"command_rad":%r,"command_a":%r,"moving":%s,'
                 '"hardware_error":%d,"phase":%s,"tick":%d,"applied":%d,"link_error":%s}')
_SIM_OBJECT_JSON = _STAMP + '"p_board_m":[%r,%r,%r],"quat_board_xyzw":[%r,%r,%r,%r],"held":%s}'
_BOOL = ("false", "true")
_PHASES = {i: json.dumps(s) for i, s in enumerate(PICK_PLACE_PHASES)}
_SOURCES = {i: json.dumps(s) for i, s in enumerate(STIFFNESS_SOURCES)}


def _slow(template: str) -> str:
    """The template for records holding a non-finite float: floats pre-formatted by _num."""
    return template.replace("%r", "%s")


_ARM_SLOW, _COMMAND_SLOW, _REFERENCE_SLOW, _STIFFNESS_SLOW, _GRIPPER_SLOW, _SIM_OBJECT_SLOW = (
    _slow(t) for t in (_ARM_JSON, _COMMAND_JSON, _REFERENCE_JSON, _STIFFNESS_JSON, _GRIPPER_JSON,
                       _SIM_OBJECT_JSON))


# The tick's five messages as one %-format, separated by newlines (JSON text of
# these templates holds none: numbers, fixed keys and json.dumps'ed names), so
# that one % and one encode format the tick and one split parts it.
_TICK_JSON = "\n".join((_ARM_JSON, _COMMAND_JSON, _REFERENCE_JSON, _STIFFNESS_JSON, _TIMING_JSON))


def _tick_layout() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Where in a :data:`TICK` tuple the five records start, and their expected
    headers in the order :meth:`Encoder.encode_tick` compares them (kind, length;
    the first kind aside, which the caller checks)."""
    starts, at = [], 0
    for rec in (ARM_STATE, COMMAND, REFERENCE, STIFFNESS, TIMING):
        starts.append(at)
        at += len(rec.unpack(bytes(rec.size)))
    heads = (ARM_STATE.size - HEADER.size, K_COMMAND, COMMAND.size - HEADER.size, K_REFERENCE,
             REFERENCE.size - HEADER.size, K_STIFFNESS, STIFFNESS.size - HEADER.size, K_TIMING,
             TIMING.size - HEADER.size)
    return tuple(starts), heads


(_A, _C, _R, _S, _T), _TICK_HEADS = _tick_layout()


def _fmt(fast: str, slow: str, sec: int, nsec: int, vals: tuple[Any, ...],
         tail: tuple[Any, ...] = ()) -> bytes:
    """``fast % (sec, nsec, *vals, *tail)``, or the ``null``-writing slow form."""
    if _finite(vals):
        return (fast % (sec, nsec, *vals, *tail)).encode()
    conv = tuple(_num(x) if type(x) is float else x for x in vals)
    return (slow % (sec, nsec, *conv, *tail)).encode()


def _read_str(buf: bytearray | memoryview, off: int, end: int) -> tuple[str, int]:
    (n,) = STR_LEN.unpack_from(buf, off)
    off += STR_LEN.size
    if off + n > end:
        raise ProtocolError("log pipe", "event string runs past its record")
    return bytes(buf[off:off + n]).decode("utf-8", "replace"), off + n


class Encoder:
    """Binary records -> ``(topic index, stamp_ns, JSON bytes)``."""

    def __init__(self, state_names: dict[int, str]) -> None:
        self.states = {code: json.dumps(name) for code, name in state_names.items()}
        # the last arm state's tool point: a tick's /reference follows its /arm/state and
        # carries the tracking error between them (NaN, written null, before any)
        self._tool_p: tuple[float, ...] = (math.nan, math.nan, math.nan)

    def encode(self, kind: int, buf: bytearray, off: int, length: int
               ) -> tuple[int, int, bytes] | None:
        """One record at ``buf[off:]`` (header included) -> message, or None if invalid.

        Raises:
            ProtocolError: the kind is unknown or the length does not match it.
        """
        fixed = _FIXED.get(kind)
        if fixed is not None:
            if HEADER.size + length != fixed.size:
                raise ProtocolError("log pipe", f"record kind {kind} with length {length}")
            v = fixed.unpack_from(buf, off)
        elif kind not in (K_EMG, K_EVENT):
            raise ProtocolError("log pipe", f"unknown record kind {kind}")
        else:
            v = None
        stamp = (v[2] if v is not None
                 else struct.unpack_from("<q", buf, off + HEADER.size)[0])
        if stamp < 0:
            return None
        sec, nsec = divmod(stamp, _NS_PER_S)
        if kind == K_ARM_STATE:
            assert v is not None
            self._tool_p = v[13:16]
            data = _fmt(_ARM_JSON, _ARM_SLOW, sec, nsec, v[3:])
        elif kind == K_COMMAND:
            assert v is not None
            state = self.states.get(v[21])
            if state is None:
                state = json.dumps(f"UNKNOWN_{v[21]}")
            sat = (_BOOL[v[18]], _BOOL[v[19]], _BOOL[v[20]])
            data = _fmt(_COMMAND_JSON, _COMMAND_SLOW, sec, nsec, v[3:18], (*sat, state))
        elif kind == K_REFERENCE:
            assert v is not None
            err = _distance(self._tool_p, v[3:6])
            data = _fmt(_REFERENCE_JSON, _REFERENCE_SLOW, sec, nsec, (*v[3:], err))
        elif kind == K_STIFFNESS:
            assert v is not None
            source = _SOURCES.get(v[5])
            if source is None:
                return None
            data = _fmt(_STIFFNESS_JSON, _STIFFNESS_SLOW, sec, nsec, v[3:5], (source,))
        elif kind == K_TIMING:
            assert v is not None
            data = (_TIMING_JSON % (sec, nsec, *v[3:])).encode()
        elif kind == K_GRIPPER:
            assert v is not None
            phase = _PHASES.get(v[7])
            if phase is None:
                return None
            data = _fmt(_GRIPPER_JSON, _GRIPPER_SLOW, sec, nsec, (*v[3:5], *v[10:12]),
                        (_BOOL[v[5]], v[6], phase, v[8], v[9], _BOOL[v[12]]))
        elif kind == K_SIM_OBJECT:
            assert v is not None
            data = _fmt(_SIM_OBJECT_JSON, _SIM_OBJECT_SLOW, sec, nsec, v[3:10], (_BOOL[v[10]],))
        elif kind == K_EMG:
            data = self._emg(buf, off, length)
        else:
            data = self._event(buf, off, length, sec, nsec)
        return _TOPIC_OF[kind], stamp, data

    def encode_tick(self, buf: bytearray, off: int) -> tuple[int, list[bytes]] | None:
        """A whole tick at ``buf[off:]`` (:data:`TICK` bytes, the caller checked that
        they are there and that the first record is ``K_ARM_STATE``) -> its stamp and
        the five messages of :data:`TICK_TOPICS`, as :meth:`encode` would make them one
        by one; or None when these bytes are not such a tick (other records follow
        the arm state, the stamps differ or are negative) or hold what only
        :meth:`encode` writes (a non-finite float, an unknown state or source code).

        The common tick's fast path: one unpack, one format and one split for the
        five records instead of five of each (``benchmarks/logwriter.py``).
        """
        v = TICK.unpack_from(buf, off)
        if (v[_A + 1], v[_C], v[_C + 1], v[_R], v[_R + 1], v[_S], v[_S + 1], v[_T], v[_T + 1]) != _TICK_HEADS:
            return None
        stamp = v[_A + 2]
        if stamp < 0 or not (stamp == v[_C + 2] == v[_R + 2] == v[_S + 2] == v[_T + 2]):
            return None
        state = self.states.get(v[_C + 21])
        source = _SOURCES.get(v[_S + 5])
        if state is None or source is None or not _finite(v):
            return None
        sec, nsec = divmod(stamp, _NS_PER_S)
        tool = v[_A + 13:_A + 16]
        err = _distance(tool, v[_R + 3:_R + 6])
        if not math.isfinite(err):  # finite points this far apart: encode writes it null
            return None
        self._tool_p = tool
        text = _TICK_JSON % (
            sec, nsec, *v[_A + 3:_C],
            sec, nsec, *v[_C + 3:_C + 18], _BOOL[v[_C + 18]], _BOOL[v[_C + 19]], _BOOL[v[_C + 20]], state,
            sec, nsec, *v[_R + 3:_S], err,
            sec, nsec, v[_S + 3], v[_S + 4], source,
            sec, nsec, *v[_T + 3:])
        return stamp, text.encode().split(b"\n")

    @staticmethod
    def _emg(buf: bytearray, off: int, length: int) -> bytes:
        if HEADER.size + length < EMG_HEAD.size:
            raise ProtocolError("log pipe", f"EMG record with length {length}")
        _, _, _, n, lost = EMG_HEAD.unpack_from(buf, off)
        if EMG_HEAD.size - HEADER.size + 16 * n != length:
            raise ProtocolError("log pipe", f"EMG record of {n} samples with length {length}")
        p = off + EMG_HEAD.size
        stamps = struct.unpack_from(f"<{n}q", buf, p)
        samples = struct.unpack_from(f"<{8 * n}b", buf, p + 8 * n)
        st = ",".join(_TIME_JSON % divmod(s, _NS_PER_S) for s in stamps)
        sm = ",".join(map(str, samples))
        return f'{{"stamps":[{st}],"samples":[{sm}],"lost":{lost}}}'.encode()

    @staticmethod
    def _event(buf: bytearray, off: int, length: int, sec: int, nsec: int) -> bytes:
        end = off + HEADER.size + length
        if HEADER.size + length < EVENT_HEAD.size:
            raise ProtocolError("log pipe", f"event record with length {length}")
        _, _, _, n_detail = EVENT_HEAD.unpack_from(buf, off)
        p = off + EVENT_HEAD.size
        fields = []
        for _ in range(4 + 2 * n_detail):
            s, p = _read_str(buf, p, end)
            fields.append(s)
        if p != end:
            raise ProtocolError("log pipe", "event record longer than its strings")
        detail = dict(zip(fields[4::2], fields[5::2], strict=True))
        msg = {"stamp": {"sec": sec, "nsec": nsec}, "kind": fields[0], "from_state": fields[1],
               "to_state": fields[2], "reason": fields[3], "detail": detail}
        return json.dumps(msg, separators=(",", ":"), ensure_ascii=False).encode()

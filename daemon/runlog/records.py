"""The run log's binary wire format: the record layout both processes share.

The control side (:class:`~reflexd.daemon.runlog.logger.Logger`, whose tick path is
:class:`~reflexd.daemon.runlog.pack.TickPath`) packs these records; the writer
process (:mod:`reflexd.daemon.runlog.writer`, decoding in
:mod:`reflexd.daemon.runlog.decode`) unpacks them. This module holds the record
kinds, their structs and limits, and the codes records carry
(:class:`StiffnessSource`, :data:`SUPERVISOR_STATE_NAMES`). The standard
library only (no numpy): the writer process imports it too.

Wire format (little-endian, one byte stream, records never split across the
batches the control side writes): every record is ``kind: u8, length: u32``
followed by ``length`` payload bytes; every payload starts with the record's
``stamp_ns: i64``. The structs below are the single definition both sides use.

====================  =====================================================
kind                  payload after the stamp
====================  =====================================================
``K_ARM_STATE``       q, qd, gimbal: 3 x 3 f64; buttons: i64; p: 3 f64
``K_COMMAND``         tau, tau_unclamped, tau_e_hat, k_imp, r: 5 x 3 f64;
                      saturated: 3 bool; supervisor state code: u8
``K_REFERENCE``       p, v, a, q: 4 x 3 f64; stiffness: f64
``K_STIFFNESS``       stiffness, activation: f64; source code: u8
``K_TIMING``          k, lateness_ns, tick_cost_ns, overruns, log_drops: i64
``K_EMG``             n: u32, lost: u32; n x i64 sample stamps; n x 8 i8
``K_EVENT``           n_detail: u16; kind, from_state, to_state, reason, then
                      n_detail key/value pairs: each ``u16 length + UTF-8``
``K_ATTACHMENT``      name length: u16; name (UTF-8); the file's bytes (the rest)
``K_GRIPPER``         position, current: f64; moving: bool; hardware error:
                      u8; pick-and-place phase code: u8; then the link's side
                      (what a replay feeds back): tick: i64; applied: i64;
                      applied command position, current: f64; link error: bool
``K_SIM_OBJECT``      position: 3 f64; orientation quaternion: 4 f64; held: bool
``K_END``             the control side's total dropped records: i64
====================  =====================================================

Events and attachments travel on the same pipe but never through the batch that a
full pipe drops: the control side queues them and retries until they are written
(:mod:`reflexd.daemon.runlog.pack`).
"""

from __future__ import annotations

import struct
from enum import IntEnum

__all__ = [
    "ARM_STATE",
    "ATTACHMENT_HEAD",
    "COMMAND",
    "EMG_HEAD",
    "END",
    "EVENT_HEAD",
    "GRIPPER",
    "PICK_PLACE_PHASES",
    "HEADER",
    "K_ARM_STATE",
    "K_ATTACHMENT",
    "K_COMMAND",
    "K_EMG",
    "K_END",
    "K_EVENT",
    "K_GRIPPER",
    "K_SIM_OBJECT",
    "K_REFERENCE",
    "K_STIFFNESS",
    "K_TIMING",
    "MAX_EVENT_STR",
    "REFERENCE",
    "SIM_OBJECT",
    "STIFFNESS",
    "STR_LEN",
    "SUPERVISOR_STATE_NAMES",
    "StiffnessSource",
    "TICK",
    "TIMING",
]

K_ARM_STATE = 1
K_COMMAND = 2
K_REFERENCE = 3
K_STIFFNESS = 4
K_TIMING = 5
K_EMG = 6
K_EVENT = 7
K_ATTACHMENT = 8
K_GRIPPER = 9
K_SIM_OBJECT = 10
K_END = 255

HEADER = struct.Struct("<BI")
#: Whole records (header included) of the fixed-size kinds.
ARM_STATE = struct.Struct("<BIq9dq3d")
COMMAND = struct.Struct("<BIq15d3?B")
REFERENCE = struct.Struct("<BIq13d")
STIFFNESS = struct.Struct("<BIqddB")
TIMING = struct.Struct("<BIq5q")
GRIPPER = struct.Struct("<BIqdd?BBqqdd?")
SIM_OBJECT = struct.Struct("<BIq7d?")
END = struct.Struct("<BIq")
#: The five fixed records of a tick (``ARM_STATE``, ``COMMAND``, ``REFERENCE``,
#: ``STIFFNESS``, ``TIMING``) as one struct: their formats joined (little-endian, no
#: padding between fields, so none between records). The control side packs a tick
#: with one ``pack_into`` of it and the writer unpacks one with one ``unpack_from``;
#: the bytes are those of the five records one after the other.
TICK = struct.Struct("<" + "".join(r.format.lstrip("<") for r in (ARM_STATE, COMMAND, REFERENCE,
                                                                   STIFFNESS, TIMING)))
#: Fixed part of the variable-size kinds (header included).
EMG_HEAD = struct.Struct("<BIqII")
EVENT_HEAD = struct.Struct("<BIqH")
ATTACHMENT_HEAD = struct.Struct("<BIqH")
STR_LEN = struct.Struct("<H")
#: Longest string of an event, UTF-8 bytes (longer ones are cut, so that an
#: event fits a tick's batch buffer).
MAX_EVENT_STR = 8192

#: Supervisor state names by code (code = index; logs store the code, so the order is fixed).
SUPERVISOR_STATE_NAMES = ("IDLE", "ARMED", "RUNNING", "STOPPING", "FAULT", "ESTOP")
#: Pick-and-place phase names by code (``/gripper/state`` field ``phase``; fixed order)
PICK_PLACE_PHASES = ("none", "grasp", "carry", "release", "done", "failed")


class StiffnessSource(IntEnum):
    """Where a tick's stiffness came from (``/emg/stiffness`` field ``source``)."""

    EMG = 0
    SKILL = 1
    SAFE = 2

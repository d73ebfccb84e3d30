"""Read a daemon run log (MCAP) back into the inputs and outputs of its control loop.

:func:`load_run_log` reads the files that :class:`~reflexd.daemon.runlog.logger.Logger`
wrote and returns a :class:`RunLog`: the ``"reflexd"`` metadata (config TOML,
skill hash, versions), the attachments (the skill file), the arm's input as an
:class:`~reflexd.drivers.replay.ArmTrack`, the EMG's as an
:class:`~reflexd.drivers.replay.EmgTrack` (ready for the replay backends of
:mod:`reflexd.drivers.replay`) and the logged ``/arm/command`` torques to
compare a replay with, the ``/events`` (a served run's tasks and loads are
replayed from them), and the ``/gripper/state`` and ``/sim/object`` messages as
they are (a pick and place replays its gripper from them:
:mod:`reflexd.daemon.loop.gripper_replay` reads their fields). The other
channels are skipped without decoding.

Reading is sequential (mcap's non-seeking ``StreamReader``, CRCs checked), so
a file cut off mid-write (kill -9, power loss) is read up to its last complete
chunk and the cut is reported in :attr:`RunLog.notes` and
:attr:`RunLog.complete`; a log rotated into parts (``run.mcap``,
``run_0001.mcap`` ...) is followed from its first file through the
``next_file`` of each part's end record.

Which tick an EMG batch belongs to. The ``/emg/raw`` log time is the batch's
first *sample* time (the armband's nominal clock), which precedes the tick in
which the loop received the batch (BLE delivery comes later, with jitter).
The daemon logs a batch in the tick that received it, before that tick's
``/arm/state``, and the writer keeps that order in the file; so a batch's
delivery tick is the tick of the next ``/arm/state`` message in file order,
and its delivery time (``EmgTrack.due_ns``) that tick's stamp minus the first
tick's. A batch after the last arm sample (a cut file) is dropped.

Errors: :class:`ReplayLogError` (a ``ValueError``) naming the file: not an
MCAP file, an MCAP file that is not a reflexd run log (a foreign file, or a
demonstration recording), a newer log format, a message that does not decode.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema

from reflexd.daemon.runlog.readable import ReadableRecords
from reflexd.daemon.runlog.schemas import (
    ARM_COMMAND_TOPIC,
    ARM_STATE_TOPIC,
    CHANNELS,
    EMG_RAW_TOPIC,
    EVENTS_TOPIC,
    GRIPPER_STATE_TOPIC,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SIM_OBJECT_TOPIC,
    stamp_from_json,
)
from reflexd.daemon.runlog.writer import END_METADATA_NAME, LOG_FORMAT, METADATA_NAME
from reflexd.drivers.errors import ReflexdError
from reflexd.drivers.replay import ArmTrack, EmgTrack
from reflexd.drivers.types import EMG_CHANNELS

__all__ = ["ReplayLogError", "RunLog", "load_run_log"]

_MAGIC = b"\x89MCAP0\r\n"
_TOPICS = (ARM_STATE_TOPIC, ARM_COMMAND_TOPIC, EMG_RAW_TOPIC, EVENTS_TOPIC, GRIPPER_STATE_TOPIC,
           SIM_OBJECT_TOPIC)


class ReplayLogError(ReflexdError, ValueError):
    """A file that cannot be replayed; the message starts with the file's name.

    Attributes:
        path: the file at fault.
        reason: what is wrong with it.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class RunLog:
    """What a run log holds for a replay (module docstring).

    Attributes:
        files: the files read, first to last part.
        metadata: the first file's ``"reflexd"`` metadata record (``config``,
            ``skill_sha256``, ``arm``, ``emg``, ``clock``, versions ...).
        attachments: name -> bytes (the skill file the run used).
        arm: the ``/arm/state`` samples, one per tick, stamps = the ticks' times (ns).
        emg: the ``/emg/raw`` batches with their delivery times.
        command_stamp_ns: (K,) int64 tick times of the ``/arm/command`` messages, ns.
        command_tau_nm: (K, 3) the torques sent, N m (NaN where the log has ``null``).
        complete: every file ended with its footer (none was cut off).
        end: the last file's ``"reflexd.end"`` record (why it ended, counts), or
            None when it has none (a cut file).
        notes: what a reader should know: a cut file, records dropped while
            logging, a writer that ended without a clean close, a missing part.
        events: the ``/events`` messages in file order, each a dict with
            ``stamp_ns`` (its log time, int), ``kind``, ``from_state``,
            ``to_state``, ``reason`` (str) and ``detail`` (str -> str).
        gripper: the ``/gripper/state`` messages in file order, each its JSON object
            with ``stamp_ns`` (its log time, int) added.
        sim_object: the ``/sim/object`` messages the same way.
    """

    files: tuple[Path, ...]
    metadata: dict[str, str]
    attachments: dict[str, bytes]
    arm: ArmTrack
    emg: EmgTrack
    command_stamp_ns: np.ndarray
    command_tau_nm: np.ndarray
    complete: bool
    end: dict[str, str] | None
    notes: tuple[str, ...]
    events: tuple[dict[str, Any], ...] = ()
    gripper: tuple[dict[str, Any], ...] = ()
    sim_object: tuple[dict[str, Any], ...] = ()

    @property
    def path(self) -> Path:
        """The log's first file."""
        return self.files[0]

    @property
    def config_text(self) -> str:
        """The run's configuration, TOML text."""
        return self.metadata["config"]

    @property
    def skill_sha256(self) -> str | None:
        """The hash of the skill the run used, as logged (None if absent)."""
        return self.metadata.get("skill_sha256")

    @property
    def ticks(self) -> int:
        """Ticks logged (``/arm/state`` samples)."""
        return len(self.arm)


class _Builder:
    """Accumulates decoded messages across the files of one log."""

    def __init__(self) -> None:
        self.arm_stamp: list[int] = []
        self.q: list[list[float]] = []
        self.qd: list[list[float]] = []
        self.gimbal: list[list[float]] = []
        self.buttons: list[int] = []
        self.p: list[list[float]] = []
        self.cmd_stamp: list[int] = []
        self.cmd_tau: list[list[float]] = []
        self.emg_tick: list[int] = []  # index of the arm sample that follows the batch
        self.emg_count: list[int] = []
        self.emg_stamps: list[int] = []
        self.emg_samples: list[int] = []
        self.emg_lost: list[int] = []
        self.events: list[dict[str, Any]] = []
        self.gripper: list[dict[str, Any]] = []
        self.sim_object: list[dict[str, Any]] = []

    def arm_track(self) -> ArmTrack:
        n = len(self.arm_stamp)
        return ArmTrack(np.array(self.arm_stamp, dtype=np.int64), _vec3s(self.q, n),
                        _vec3s(self.qd, n), _vec3s(self.gimbal, n),
                        np.array(self.buttons, dtype=np.int64), _vec3s(self.p, n))

    def emg_track(self) -> EmgTrack:
        n_arm = len(self.arm_stamp)
        keep = sum(1 for k in self.emg_tick if k < n_arm)  # ticks rise: a prefix is kept
        if keep == 0:
            return EmgTrack.empty()
        t0 = self.arm_stamp[0]
        due = np.array([self.arm_stamp[k] - t0 for k in self.emg_tick[:keep]], dtype=np.int64)
        counts = np.array(self.emg_count[:keep], dtype=np.int64)
        bounds = np.concatenate(([0], np.cumsum(counts)))
        s = int(bounds[-1])
        samples = np.array(self.emg_samples[:s * EMG_CHANNELS], dtype=np.int8)
        return EmgTrack(due, bounds, np.array(self.emg_stamps[:s], dtype=np.int64),
                        samples.reshape(s, EMG_CHANNELS),
                        np.array(self.emg_lost[:keep], dtype=np.int64))


def _vec3s(rows: list[list[float]], n: int) -> np.ndarray:
    return np.array(rows, dtype=np.float64).reshape(n, 3)


def _floats(v: Any) -> list[float]:
    """A JSON array of 3 numbers (``null`` = a non-finite float) -> 3 floats."""
    if not isinstance(v, list) or len(v) != 3:
        raise ValueError(f"expected 3 numbers, got {v!r}")
    out = [math.nan if x is None else x for x in v]
    if not all(type(x) in (float, int) for x in out):
        raise ValueError(f"expected 3 numbers, got {v!r}")
    return [float(x) for x in out]


def _decode(b: _Builder, topic: str, log_time: int, data: bytes) -> None:
    """One message into the builder; ValueError/KeyError/TypeError when it does not decode."""
    d = json.loads(data)
    if topic == ARM_STATE_TOPIC:
        q, qd, g, p = (_floats(d["q_rad"]), _floats(d["qd_rad_s"]), _floats(d["gimbal_rad"]),
                       _floats(d["p_board_tool_m"]))
        buttons = d["buttons"]
        if type(buttons) is not int:
            raise ValueError(f"buttons: expected an integer, got {buttons!r}")
        b.arm_stamp.append(log_time)
        b.q.append(q)
        b.qd.append(qd)
        b.gimbal.append(g)
        b.buttons.append(buttons)
        b.p.append(p)
    elif topic == ARM_COMMAND_TOPIC:
        tau = _floats(d["tau_nm"])
        b.cmd_stamp.append(log_time)
        b.cmd_tau.append(tau)
    elif topic in (GRIPPER_STATE_TOPIC, SIM_OBJECT_TOPIC):
        if not isinstance(d, dict):
            raise ValueError(f"expected an object, got {d!r}")
        (b.gripper if topic == GRIPPER_STATE_TOPIC else b.sim_object).append({**d, "stamp_ns": log_time})
    elif topic == EVENTS_TOPIC:
        detail = d.get("detail", {})
        if not isinstance(detail, dict):
            raise ValueError(f"detail: expected an object, got {detail!r}")
        b.events.append({"stamp_ns": log_time, "kind": str(d["kind"]), "from_state": str(d["from_state"]),
                         "to_state": str(d["to_state"]), "reason": str(d["reason"]),
                         "detail": {str(k): str(v) for k, v in detail.items()}})
    else:
        stamps = [stamp_from_json(s) for s in d["stamps"]]
        samples = d["samples"]
        lost = d.get("lost", 0)
        if (not isinstance(samples, list) or len(samples) != EMG_CHANNELS * len(stamps)
                or not all(type(x) is int and -128 <= x <= 127 for x in samples)):
            raise ValueError(f"samples: expected {EMG_CHANNELS} x {len(stamps)} int8 counts")
        if type(lost) is not int or lost < 0:
            raise ValueError(f"lost: expected an integer >= 0, got {lost!r}")
        b.emg_tick.append(len(b.arm_stamp))
        b.emg_count.append(len(stamps))
        b.emg_stamps.extend(stamps)
        b.emg_samples.extend(samples)
        b.emg_lost.append(lost)


@dataclass
class _FileResult:
    metadata: dict[str, str] | None
    end: dict[str, str] | None
    complete: bool
    stop_reason: str


def _read_file(path: Path, b: _Builder, attachments: dict[str, bytes], part: int) -> _FileResult:
    """Read one file of the log into ``b``; raises ReplayLogError for a file that is not
    part ``part`` of a reflexd run log."""
    try:
        f = open(path, "rb")  # closed by the with below
    except OSError as e:
        raise ReplayLogError(path, f"cannot read: {e.strerror or e}") from None
    with f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise ReplayLogError(path, "not an MCAP file (no MCAP magic at its start)")
        size = os.fstat(f.fileno()).st_size
        f.seek(0)
        res = _FileResult(None, None, False, "")
        schemas: dict[int, Schema] = {}
        topic_of: dict[int, str | None] = {}
        readable = ReadableRecords(f, size)
        for rec in readable:
            if isinstance(rec, Metadata):
                if rec.name == METADATA_NAME and res.metadata is None:
                    res.metadata = _check_metadata(path, dict(rec.metadata), part)
                elif rec.name == END_METADATA_NAME:
                    res.end = dict(rec.metadata)
                continue
            if isinstance(rec, Footer):
                res.complete = True
                continue
            if res.metadata is None and isinstance(rec, (Schema, Channel, Message, Attachment)):
                raise ReplayLogError(path, f"not a reflexd run log (no {METADATA_NAME!r} metadata "
                                           "record before its data)")
            if isinstance(rec, Attachment):
                attachments.setdefault(rec.name, bytes(rec.data))
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                topic_of[rec.id] = _check_channel(path, rec, schemas)
            elif isinstance(rec, Message):
                if rec.channel_id not in topic_of:
                    raise ReplayLogError(path, f"message on undeclared channel id {rec.channel_id}")
                topic = topic_of[rec.channel_id]
                if topic is None:
                    continue
                try:
                    _decode(b, topic, rec.log_time, rec.data)
                except (ValueError, KeyError, TypeError) as e:
                    raise ReplayLogError(path, f"{topic} message at log time {rec.log_time} ns "
                                               f"does not decode: {e}") from None
        if readable.error is not None:
            e = readable.error
            res.stop_reason = (f"cut off at byte {size} (no footer: the writer did not finish it, e.g. "
                               "kill -9 or power loss)" if readable.cut_off
                               else f"damaged near byte {readable.stopped_at} ({type(e).__name__}: {e})")
        if res.metadata is None:
            if res.stop_reason:
                raise ReplayLogError(path, f"{res.stop_reason}, before its {METADATA_NAME!r} "
                                           "metadata record: nothing to replay")
            raise ReplayLogError(path, f"not a reflexd run log (no {METADATA_NAME!r} metadata record)")
        return res


def _check_metadata(path: Path, md: dict[str, str], part: int) -> dict[str, str]:
    kind = md.get("kind")
    if kind != "run":
        what = "a demonstration recording" if kind in (None, "recording") else f"kind {kind!r}"
        raise ReplayLogError(path, f"not a reflexd run log ({what}; replay reads the logs that "
                                   "`reflexd run --log` writes)")
    try:
        fmt = int(md.get("format", ""))
    except ValueError:
        raise ReplayLogError(path, f"log format {md.get('format')!r} is not a number") from None
    if fmt > LOG_FORMAT:
        raise ReplayLogError(path, f"log format {fmt} is newer than this reflexd reads "
                                   f"({LOG_FORMAT}); upgrade reflexd")
    if "config" not in md:
        raise ReplayLogError(path, "the run log's metadata has no config")
    got_part = md.get("part", "0")
    if got_part != str(part):
        if part == 0:
            raise ReplayLogError(path, f"part {got_part} of a rotated log: a replay starts at the "
                                       "log's first file")
        raise ReplayLogError(path, f"expected part {part} of the log, found part {got_part}")
    return md


def _check_channel(path: Path, ch: Channel, schemas: dict[int, Schema]) -> str | None:
    """The topic to decode for a channel, None to skip it; refuses a wrong schema."""
    if ch.topic not in _TOPICS:
        return None
    s = schemas.get(ch.schema_id)
    name = s.name if s is not None else ""
    enc = (s.encoding if s is not None else "", ch.message_encoding)
    expected = CHANNELS[ch.topic][0]
    if name != expected or enc != (SCHEMA_ENCODING, MESSAGE_ENCODING):
        raise ReplayLogError(path, f"channel {ch.topic} has schema {name!r} ({enc[0] or 'none'}/"
                                   f"{enc[1]}), expected {expected!r} "
                                   f"({SCHEMA_ENCODING}/{MESSAGE_ENCODING}): not a reflexd run log")
    return ch.topic


def load_run_log(path: str | os.PathLike[str]) -> RunLog:
    """Read the run log at ``path`` (its first file; later parts are followed).

    Returns:
        The :class:`RunLog`. A cut-off or damaged file is read up to its last
        complete chunk (noted in ``notes``, ``complete`` False).

    Raises:
        ReplayLogError: the file cannot be read, is not an MCAP file, is not a
            reflexd run log (or is a later part of one), has a newer format or
            a message that does not decode; or the log holds no arm sample.
    """
    first = Path(path)
    b = _Builder()
    attachments: dict[str, bytes] = {}
    files: list[Path] = []
    notes: list[str] = []
    metadata: dict[str, str] | None = None
    end: dict[str, str] | None = None
    complete = True
    current: Path | None = first
    part = 0
    while current is not None:
        res = _read_file(current, b, attachments, part)
        files.append(current)
        if metadata is None:
            metadata = res.metadata
        end = res.end
        current = None
        if not res.complete:
            complete = False
            notes.append(f"{files[-1]}: {res.stop_reason or 'no footer'}; read up to its last "
                         f"complete chunk ({len(b.arm_stamp)} ticks)")
            break
        if res.end is not None:
            reason = res.end.get("reason", "")
            if reason not in ("close", "rotated"):
                notes.append(f"{files[-1]}: the writer ended it with reason {reason!r} "
                             "(the daemon did not close the log)")
            nxt = res.end.get("next_file")
            if nxt:
                candidate = files[-1].with_name(nxt)
                if candidate.exists():
                    current = candidate
                    part += 1
                else:
                    notes.append(f"{files[-1]}: the log continues in {nxt}, which is missing; "
                                 "read up to the end of this part")
    assert metadata is not None
    if end is not None:
        for key, what in (("control_drops", "records were dropped before the writer"),
                          ("invalid_records", "records were skipped as invalid")):
            try:
                n = int(end.get(key, "0"))
            except ValueError:
                n = 0
            if n > 0:
                notes.append(f"{n} {what}: some ticks may be missing from the log")
    if not b.arm_stamp:
        raise ReplayLogError(first, "the log holds no /arm/state sample: nothing to replay")
    return RunLog(files=tuple(files), metadata=metadata, attachments=attachments,
                  arm=b.arm_track(), emg=b.emg_track(),
                  command_stamp_ns=np.array(b.cmd_stamp, dtype=np.int64),
                  command_tau_nm=np.array(b.cmd_tau, dtype=np.float64).reshape(-1, 3),
                  complete=complete, end=end, notes=tuple(notes), events=tuple(b.events),
                  gripper=tuple(b.gripper), sim_object=tuple(b.sim_object))

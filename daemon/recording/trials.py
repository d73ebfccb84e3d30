"""Demonstration recordings: one :class:`~reflexd.drivers.types.Trial` per MCAP file.

A recording holds, in log-time order after a leading ``/demo/trial`` message:

* ``/demo/trial`` (``reflexd.DemoTrial``): trial id, label, task, obstacle,
  meta; log time ``t0_ns``;
* ``/arm/state`` (``reflexd.ArmState``): one message per arm sample;
* ``/emg/raw`` (``reflexd.EmgBatch``): EMG samples in batches of 2, as the
  armband delivers them; the log time is the batch's first sample.

and a metadata record ``"reflexd"`` (format version, ``kind`` --
``"demonstration"``, or ``"calibration"`` for a calibration recording, whose
label has kind ``"calibration"``: :mod:`reflexd.daemon.recording.calibration` --
and software versions) at the start of the file. Schemas live in :mod:`reflexd.daemon.runlog.schemas`.

Times: a sample at ``t_s`` seconds is stamped with the integer
``t0_ns + round(t_s * 1e9)`` ns (log time, publish time and the message's
``stamp``). The message also carries ``t_s`` itself, because
``(ns - t0_ns) / 1e9`` can differ from the original by an ulp (``k * 0.001``
is not always ``k / 1000``); the reader checks that it rounds to the stamp and
falls back to ``(ns - t0_ns) / 1e9`` for messages without it. Every float
travels as a shortest-repr JSON number, so the round trip is bit-identical.

Files are written directly to their final name in 64 KiB zstd chunks (the
``/demo/trial`` message in a chunk of its own), so a recording cut off
mid-write (power loss, kill -9) keeps every complete chunk;
:func:`read_trial` reads such a file sequentially and returns what survives,
with ``meta["truncated"] == "true"``.

The checks that validate and decode each message (and :class:`RecordingError`)
are in :mod:`reflexd.daemon.recording.decode`.
"""

from __future__ import annotations

import io
import json
import logging
import os
import platform
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mcap
import numpy as np
from mcap.records import Channel, Footer, Message, Metadata, Schema

from reflexd import __version__
from reflexd.daemon.recording.decode import (
    ARM_VECTORS,
    PathLike,
    RecordingError,
    ns_offsets,
    parse_arm,
    parse_demo,
    parse_emg,
    parse_gripper,
)
from reflexd.daemon.runlog.mcapfile import ChunkedWriter
from reflexd.daemon.runlog.readable import ReadableRecords
from reflexd.daemon.runlog.schemas import (
    ARM_STATE_TOPIC,
    CHANNELS,
    DEMO_TRIAL_TOPIC,
    EMG_RAW_TOPIC,
    GRIPPER_STATE_TOPIC,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    known_schema_names,
    schema_data,
    stamp_to_json,
)
from reflexd.drivers.types import Trial

__all__ = ["METADATA_NAME", "RECORDING_FORMAT", "find_recordings", "read_trial", "read_trials", "write_trial"]

logger = logging.getLogger(__name__)

#: Version of the recording layout; readers refuse files with a newer one.
RECORDING_FORMAT = 1
#: Name of the MCAP metadata record holding the format and software versions.
METADATA_NAME = "reflexd"
#: Uncompressed chunk size: small enough that a truncated file loses little.
DEFAULT_CHUNK_SIZE = 64 * 1024

_MAGIC = b"\x89MCAP0\r\n"
_TOPICS = (DEMO_TRIAL_TOPIC, ARM_STATE_TOPIC, EMG_RAW_TOPIC)
#: the channels a recording has only when it holds such samples (a gripper attached)
_OPTIONAL_TOPICS = (GRIPPER_STATE_TOPIC,)
_READ_TOPICS = _TOPICS + _OPTIONAL_TOPICS


# ---------------------------------------------------------------- writing

def _finite(path: Path, name: str, a: Any, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape[arr.ndim - len(shape_tail):] != shape_tail or not np.all(np.isfinite(arr)):
        raise RecordingError(path, f"cannot write: {name} must be finite numbers")
    return arr


def _versions() -> dict[str, str]:
    return {"reflexd": __version__, "python": platform.python_version(),
            "numpy": np.__version__, "mcap": getattr(mcap, "__version__", "unknown")}


@dataclass
class _Checked:
    """A trial's samples, checked writable and converted to what the messages carry."""

    t_s: np.ndarray  # (T,) float64
    emg_t: np.ndarray  # (N,) float64
    vecs: dict[str, list[list[float]]]  # ARM_VECTORS -> T rows of 3
    emg: np.ndarray  # (N, 8) integers
    buttons: np.ndarray  # (T,) non-negative integers
    meta: dict[str, str]
    obstacle: dict[str, Any] | None
    arm_ns: list[int]  # absolute stamps, Python ints
    emg_ns: list[int]
    gripper: list[list[float]] | None = None  # (G, 4) rows
    gripper_ns: list[int] | None = None


def _check(p: Path, trial: Trial) -> _Checked:
    """Check every sample of ``trial`` before anything is written.

    Raises:
        RecordingError: the trial cannot be represented in a recording.
    """
    t_s = _finite(p, "t_s", trial.t_s)
    emg_t = _finite(p, "emg_t_s", trial.emg_t_s)
    vecs = {k: _finite(p, k, getattr(trial, k), (3,)).tolist() for k in ARM_VECTORS}
    emg = np.asarray(trial.emg)
    if emg.size and (emg.dtype.kind not in "iu" or emg.min() < -128 or emg.max() > 127):
        raise RecordingError(p, "cannot write: emg must be integers in the int8 range")
    buttons = np.asarray(trial.buttons)
    if buttons.size and (buttons.dtype.kind not in "iub" or buttons.min() < 0):
        raise RecordingError(p, "cannot write: buttons must be non-negative integers")
    if np.abs(np.concatenate([t_s, emg_t])).max(initial=0.0) > 9e9:  # keep int64 ns exact
        raise RecordingError(p, "cannot write: times beyond +-9e9 s")
    meta = dict(trial.meta)
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise RecordingError(p, "cannot write: meta must map strings to strings")
    obstacle = None
    if trial.obstacle is not None:
        o = trial.obstacle
        obstacle = {"p_board_m": _finite(p, "obstacle.p_board_m", o.p_board_m, (2,)).tolist(),
                    "height_m": float(o.height_m), "size_m": float(o.size_m)}
    t0 = int(trial.t0_ns)
    arm_ns = (t0 + ns_offsets(t_s).astype(object)).tolist()  # Python ints: no int64 overflow
    emg_ns = (t0 + ns_offsets(emg_t).astype(object)).tolist()
    if min(arm_ns + emg_ns + [t0]) < 0:
        raise RecordingError(p, "cannot write: a sample's absolute time t0_ns + t_s*1e9 is < 0")
    c = _Checked(t_s, emg_t, vecs, emg, buttons, meta, obstacle, arm_ns, emg_ns)
    if trial.gripper_t_s is not None:
        g_t = _finite(p, "gripper_t_s", trial.gripper_t_s)
        c.gripper = _finite(p, "gripper", trial.gripper, (4,)).tolist()
        c.gripper_ns = (t0 + ns_offsets(g_t).astype(object)).tolist()
        if min(c.gripper_ns, default=0) < 0:
            raise RecordingError(p, "cannot write: a gripper reading's time is < 0")
    return c


def _demo_message(p: Path, trial: Trial, c: _Checked) -> dict[str, Any]:
    """The ``/demo/trial`` message of ``trial``.

    Raises:
        RecordingError: the task's start or goal is not 3 finite numbers.
    """
    demo = {"trial_id": str(trial.trial_id), "t0": stamp_to_json(int(trial.t0_ns)),
            "label": trial.label.to_dict(),
            "start_board_m": _finite(p, "start_board_m", trial.start_board_m, (3,)).tolist(),
            "goal_board_m": _finite(p, "goal_board_m", trial.goal_board_m, (3,)).tolist(),
            "synthetic": bool(trial.synthetic), "meta": c.meta}
    if c.obstacle is not None:  # omitted, not null, when absent (Foxglove: one type per field)
        demo["obstacle"] = c.obstacle
    return demo


def _sample_messages(c: _Checked, dumps: Callable[[Any], str]) -> list[tuple[int, str, int, bytes]]:
    """The ``/arm/state`` and ``/emg/raw`` messages as ``(log_time, topic, sequence,
    payload)``, in log-time order (arm before EMG on equal times)."""
    msgs: list[tuple[int, str, int, bytes]] = []
    q, qd, g, pt = (c.vecs[k] for k in ARM_VECTORS)
    # t_s travels too: the ns stamp alone would give back (ns - t0) / 1e9, which can
    # differ by an ulp from the original (e.g. k * 0.001 vs k / 1000).
    t_list, emg_t_list = c.t_s.tolist(), c.emg_t.tolist()
    for i, (ns, b) in enumerate(zip(c.arm_ns, c.buttons.tolist(), strict=True)):
        msgs.append((ns, ARM_STATE_TOPIC, i, dumps(
            {"stamp": stamp_to_json(ns), "t_s": t_list[i], "q_rad": q[i], "qd_rad_s": qd[i],
             "gimbal_rad": g[i], "buttons": int(b), "p_board_tool_m": pt[i]}).encode()))
    flat = c.emg.astype(np.int64).reshape(-1).tolist()  # sample-major, 8 per sample
    emg_ns = c.emg_ns
    for j, k in enumerate(range(0, len(emg_ns), 2)):  # batches of 2, as the MYO delivers them
        msgs.append((emg_ns[k], EMG_RAW_TOPIC, j, dumps(
            {"stamps": [stamp_to_json(ns) for ns in emg_ns[k:k + 2]], "t_s": emg_t_list[k:k + 2],
             "samples": flat[8 * k:8 * (k + 2)], "lost": 0}).encode()))
    if c.gripper is not None and c.gripper_ns is not None:
        for j, (ns, (pos, cur, moving, hw)) in enumerate(zip(c.gripper_ns, c.gripper, strict=True)):
            msgs.append((ns, GRIPPER_STATE_TOPIC, j, dumps(
                {"stamp": stamp_to_json(ns), "position_rad": pos, "current_a": cur, "moving": bool(moving),
                 "hardware_error": int(hw), "phase": "none"}).encode()))
    msgs.sort(key=lambda m: m[0])  # stable: arm stays before EMG on equal times
    return msgs


def _claim(p: Path) -> None:
    """Create ``p`` empty and exclusively (``O_EXCL``): the name is this writer's, even
    against a writer racing it; FileExistsError naming it when a file is there."""
    try:
        os.close(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    except FileExistsError:
        raise FileExistsError(f"{p}: a recording exists there; it is not replaced") from None


def _write_mcap(p: Path, trial_id: str, t0: int, demo: bytes,
                msgs: list[tuple[int, str, int, bytes]], chunk_size: int, kind: str) -> None:
    """Write the recording's MCAP file at ``p`` and fsync it.

    Raises:
        OSError: the file cannot be written.
    """
    with open(p, "wb") as f:
        # the run log's chunk writer (one struct.pack a message; mcap's Writer spends
        # about 6 us building each), chunking as mcap's Writer does at its zstd level:
        # the same bytes
        w = ChunkedWriter(f, level=3)
        w.start(profile="", library=f"reflexd {__version__}")
        # Outside any chunk, right after the header: survives any truncation
        # that leaves the trial readable.
        w.add_metadata(METADATA_NAME, {"format": str(RECORDING_FORMAT), "kind": kind,
                                       "trial_id": trial_id, **_versions()})
        ids = {}
        present = {topic for _, topic, _, _ in msgs}
        for topic in _TOPICS + tuple(t for t in _OPTIONAL_TOPICS if t in present):
            sid = w.register_schema(CHANNELS[topic][0], SCHEMA_ENCODING, schema_data(topic))
            ids[topic] = w.register_channel(topic, MESSAGE_ENCODING, sid)
        w.add_message(ids[DEMO_TRIAL_TOPIC], t0, demo, t0, 0)
        w.flush()  # a chunk of its own: the trial's label survives even an early cut
        add = w.add_message
        for ns, topic, seq, data in msgs:
            add(ids[topic], ns, data, ns, seq)
            if w.open_chunk_bytes > chunk_size:
                w.flush()
        w.finish()
        f.flush()
        os.fsync(f.fileno())  # a demonstration is expensive to repeat


def write_trial(path: PathLike, trial: Trial, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                overwrite: bool = True) -> Path:
    """Write ``trial`` as one MCAP file at ``path`` and return the path.

    Args:
        path: destination file (conventionally ``*.mcap``); written in place,
            not through a temporary name, so an interrupted write leaves a
            readable prefix.
        trial: the trial; float arrays must be finite, ``emg`` within int8,
            ``buttons`` non-negative integers, ``t0_ns + t_s * 1e9 >= 0``.
        chunk_size: uncompressed bytes per zstd chunk (the most a truncation loses).
        overwrite: replace an existing file at ``path`` (the default, for the
            library's callers that own their paths); False creates the file
            exclusively (``O_EXCL``), so a recording already there is never
            replaced, even by a writer racing this one: what the commands that
            write recordings use (``reflexd synth`` without ``--overwrite``,
            ``reflexd record``'s numbered trials).

    Raises:
        RecordingError: the trial cannot be represented (checked before the file
            is opened, so no file is left behind).
        FileExistsError: ``path`` exists and ``overwrite`` is False (nothing written).
        OSError: the file cannot be written.
    """
    p = Path(path)
    checked = _check(p, trial)
    dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
    demo = dumps(_demo_message(p, trial, checked)).encode()
    msgs = _sample_messages(checked, dumps)
    kind = "calibration" if trial.label.kind == "calibration" else "demonstration"
    if not overwrite:
        _claim(p)
    _write_mcap(p, str(trial.trial_id), int(trial.t0_ns), demo, msgs, chunk_size, kind)
    return p


# ---------------------------------------------------------------- reading

@dataclass
class _Scan:
    """What a sequential pass over the file found."""

    metadata: dict[str, str] | None = None
    messages: dict[str, list[bytes]] = field(default_factory=lambda: {t: [] for t in _READ_TOPICS})
    bad_channels: dict[str, str] = field(default_factory=dict)  # topic -> why
    complete: bool = False
    stop_reason: str = ""


def _scan(p: Path, data: bytes) -> _Scan:
    """Read every record up to the footer, or up to the first unreadable byte."""
    scan = _Scan()
    schemas: dict[int, Schema] = {}
    channels: dict[int, str | None] = {}  # id -> recording topic, or None to skip
    known = known_schema_names()
    readable = ReadableRecords(io.BytesIO(data), len(data))
    for rec in readable:
        if isinstance(rec, Message):
            if rec.channel_id not in channels:
                raise RecordingError(p, f"message on undeclared channel id {rec.channel_id}")
            topic = channels[rec.channel_id]
            if topic is not None:
                scan.messages[topic].append(rec.data)
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            s = schemas.get(rec.schema_id)
            name = s.name if s is not None else ""
            enc = (s.encoding if s is not None else "", rec.message_encoding)
            expected = CHANNELS.get(rec.topic, (None,))[0]
            ok_enc = enc == (SCHEMA_ENCODING, MESSAGE_ENCODING)
            if rec.topic in _READ_TOPICS and (name != expected or not ok_enc):
                scan.bad_channels[rec.topic] = (
                    f"channel {rec.topic} has schema {name!r} ({enc[0] or 'none'}/{enc[1]}), "
                    f"expected {expected!r} ({SCHEMA_ENCODING}/{MESSAGE_ENCODING})")
            elif rec.topic not in _READ_TOPICS and (name not in known or not ok_enc):
                scan.bad_channels[rec.topic] = (
                    f"channel {rec.topic} has unknown schema {name!r} (not a reflexd recording?)")
            ok = rec.topic in _READ_TOPICS and rec.topic not in scan.bad_channels
            channels[rec.id] = rec.topic if ok else None
        elif isinstance(rec, Metadata) and rec.name == METADATA_NAME and scan.metadata is None:
            scan.metadata = dict(rec.metadata)
        elif isinstance(rec, Footer):
            scan.complete = True
    if readable.error is not None:  # the rest is unusable, cut off or damaged
        scan.complete = False
        e = readable.error
        scan.stop_reason = (f"truncated at byte {len(data)} (no footer)" if readable.cut_off
                            else f"corrupt near byte {readable.stopped_at} ({type(e).__name__}: {e})")
    return scan


def _check_format(p: Path, md: dict[str, str]) -> None:
    try:
        fmt = int(md.get("format", ""))
    except ValueError:
        raise RecordingError(p, f"metadata {METADATA_NAME!r} has no valid 'format' "
                                f"(got {md.get('format')!r})") from None
    if fmt > RECORDING_FORMAT:
        raise RecordingError(p, f"recording format {fmt} is newer than this reflexd supports "
                                f"({RECORDING_FORMAT}); upgrade reflexd")


def read_trial(path: PathLike) -> Trial:
    """Read the recording at ``path`` written by :func:`write_trial`.

    Returns a :class:`Trial` with float64 arrays (``t_s`` (T,), vectors (T, 3)),
    ``buttons`` (T,) int64, ``emg`` (N, 8) int8 and ``emg_t_s`` (N,) float64.
    A file cut off mid-write yields the samples of its complete chunks, with
    ``meta["truncated"] = "true"`` and a logged warning. EMG samples reported
    lost by the recorder are counted in ``meta["emg_lost"]`` (absent if none).

    Raises:
        RecordingError: the file is missing, not MCAP, not a reflexd recording,
            of a newer format, malformed (the field and message are named), or
            truncated before its ``/demo/trial`` message or second arm sample.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise RecordingError(p, "no such file") from None
    except OSError as e:
        raise RecordingError(p, f"cannot read ({e.strerror or e})") from None
    if not data:
        raise RecordingError(p, "empty file (not an MCAP file)")
    if data[:len(_MAGIC)] != _MAGIC:
        raise RecordingError(p, "not an MCAP file (bad magic)")
    scan = _scan(p, data)
    trunc = "" if scan.complete else f"file {scan.stop_reason}; "
    if scan.metadata is not None:
        _check_format(p, scan.metadata)
    for topic in _TOPICS:
        if topic in scan.bad_channels:
            raise RecordingError(p, scan.bad_channels[topic])
    demos = scan.messages[DEMO_TRIAL_TOPIC]
    if not demos:
        raise RecordingError(p, f"{trunc}no /demo/trial message" +
                             (" survives" if trunc else " (not a reflexd recording?)"))
    if len(demos) > 1:
        raise RecordingError(p, f"{len(demos)} /demo/trial messages (one trial per recording)")
    if scan.bad_channels:
        raise RecordingError(p, next(iter(scan.bad_channels.values())))
    if scan.metadata is None:
        raise RecordingError(p, f"{trunc}no {METADATA_NAME!r} metadata record "
                                "(not a reflexd recording?)")
    n_arm = len(scan.messages[ARM_STATE_TOPIC])
    if n_arm < 2:
        raise RecordingError(p, f"{trunc}{n_arm} /arm/state message(s)"
                                f"{' survive' if trunc else ''}, need at least 2")

    demo = parse_demo(p, demos[0])
    t0 = demo.pop("t0_ns")
    t_s, arm = parse_arm(p, scan.messages[ARM_STATE_TOPIC], t0)
    emg_t_s, emg, lost = parse_emg(p, scan.messages[EMG_RAW_TOPIC], t0)
    gripper_t_s, gripper = parse_gripper(p, scan.messages[GRIPPER_STATE_TOPIC], t0)
    meta = dict(demo.pop("meta"))
    if lost:
        meta["emg_lost"] = str(lost)
    if trunc:
        meta["truncated"] = "true"
        logger.warning("%s: %skept %d arm and %d EMG samples from the complete chunks",
                       p, trunc, n_arm, len(emg_t_s))
    try:
        return Trial(t_s=t_s, emg_t_s=emg_t_s, emg=emg, t0_ns=t0, meta=meta, gripper_t_s=gripper_t_s,
                     gripper=gripper, **arm, **demo)
    except (ValueError, OverflowError) as e:
        raise RecordingError(p, f"inconsistent recording ({e})") from None


def find_recordings(dir_or_paths: PathLike | Iterable[PathLike]) -> list[Path]:
    """Expand directories to their ``*.mcap`` files (sorted by name); keep files as given.

    Raises:
        RecordingError: a given path does not exist.
    """
    items = [dir_or_paths] if isinstance(dir_or_paths, (str, os.PathLike)) else dir_or_paths
    out: list[Path] = []
    for item in items:
        q = Path(item)
        if q.is_dir():
            out.extend(sorted(f for f in q.glob("*.mcap") if f.is_file()))
        elif q.exists():
            out.append(q)
        else:
            raise RecordingError(q, "no such file or directory")
    return out


def read_trials(paths: PathLike | Iterable[PathLike], *, include_calibration: bool = False) -> list[Trial]:
    """:func:`read_trial` on every file of :func:`find_recordings` ``(paths)``, in order.

    Calibration recordings (label kind ``"calibration"``, written by ``reflexd
    record --calibrate``) are demonstrations of nothing: they are left out
    (and logged) unless ``include_calibration``, so a reader of demonstrations
    never gets one. :func:`read_trial` reads either kind.

    Raises:
        RecordingError: from the first file that cannot be read.
    """
    out = []
    for q in find_recordings(paths):
        trial = read_trial(q)
        if trial.label.kind == "calibration" and not include_calibration:
            logger.info("%s: a calibration recording, not a demonstration: left out", q)
            continue
        out.append(trial)
    return out

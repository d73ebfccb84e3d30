"""The MCAP writer process: binary records from a pipe -> JSON messages -> zstd MCAP files.

This is the far side of :class:`reflexd.daemon.runlog.logger.Logger`. The control
process only packs numbers into fixed binary records and hands whole batches
to a pipe; everything slow (JSON encoding, zstd compression, file I/O, chunk
closes of several milliseconds) happens here, in a process of its own, so it
neither holds the control thread's GIL nor blocks it.

Wire format: the records of :mod:`reflexd.daemon.runlog.records` (the structs
both sides use); :mod:`reflexd.daemon.runlog.decode` turns each into a JSON
message (log times, float spelling, invalid records: see there). This module
is the process (:func:`run_writer`) and its files.

Files: ``path`` first, then ``<stem>_0001<suffix>``, ``_0002`` ... when a
rotation limit is hit (see :func:`part_path`). Every file is complete and
self-contained: header, a ``"reflexd"`` metadata record (format, config,
versions, the caller's metadata such as the skill hash, the part number), the
attachments (the skill file), then zstd chunks; at the end a
``"reflexd.end"`` metadata record (why the file ended, counts), the summary and
the footer. The writer closes a chunk itself when its uncompressed messages
reach ``chunk_bytes`` or when it has been open ``flush_interval_s`` (wall
clock), and hands each chunk to the OS at once, so a kill -9 of either process
loses at most the open chunk (and what sits in the pipe): the file stays
readable by a non-seeking reader up to its last complete chunk.

Pacing: the writer waits for data, reads all there is, then pauses
``read_interval_s`` (20 ms; only a signal ends the pause early) before it
looks again, so a busy pipe wakes it about 50 times a second rather than at
every tick: on this 2-core machine a wake-up per tick measurably slowed the
control thread's hand-off. Throughput is about 50 000 messages/s (10 us each,
most of it in mcap's Python ``add_message``), i.e. about 10 000 ticks/s.

Rotation is decided on the records' log time (deterministic in lockstep and
replay): by size when the file has reached ``rotate_bytes`` at a chunk
boundary, by duration when a record's stamp is ``rotate_s`` or more after the
file's first message. A rotation happens only where the stamp changes, so the
records of one tick stay in one file.

How a file ends: an end marker from :meth:`Logger.close` (``"close"``); the
pipe's write end closing without one, i.e. the control process died
(``"eof"``); SIGTERM (``"sigterm"``: what is in the pipe is read first); a
protocol error or an I/O error (``"error"``, exit status 1). SIGINT is ignored:
a Ctrl-C in a terminal reaches the whole process group, and the daemon closes
the logger itself.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import platform
import re
import select
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import IO, Any

import mcap
import zstandard
from mcap.writer import CompressionType, Writer

from reflexd import __version__
from reflexd.daemon.runlog.decode import TOPICS, Encoder
from reflexd.daemon.runlog.records import END, HEADER, K_END
from reflexd.daemon.runlog.schemas import CHANNELS, MESSAGE_ENCODING, SCHEMA_ENCODING, schema_data
from reflexd.drivers.errors import ProtocolError

__all__ = [
    "END_METADATA_NAME", "LOG_FORMAT", "METADATA_NAME", "RESERVED_METADATA_KEYS", "WriterConfig",
    "WriterSummary", "log_files", "part_path", "run_writer", "software_versions", "stray_parts",
]

logger = logging.getLogger(__name__)

#: Version of the run-log layout (metadata key ``format``).
LOG_FORMAT = 1
#: Name of the metadata record at the start of every file.
METADATA_NAME = "reflexd"
#: Name of the metadata record written just before the summary.
END_METADATA_NAME = "reflexd.end"
#: Keys of the ``"reflexd"`` metadata record the writer fills itself.
RESERVED_METADATA_KEYS = frozenset({"format", "kind", "part", "config"})

_READ_BYTES = 1 << 20
_MESSAGE_OVERHEAD = 31  # bytes of an MCAP Message record around its data


# ---------------------------------------------------------------- configuration

@dataclass(frozen=True)
class WriterConfig:
    """Everything the writer process needs; picklable (it crosses the spawn).

    Attributes:
        path: first file; later parts per :func:`part_path`.
        metadata: the ``"reflexd"`` metadata record without the part number
            (format, kind, config, versions and the caller's keys).
        attachments: name -> bytes, written into every file.
        state_names: supervisor state code -> name, for ``/arm/command``.
        t0_ns: log and create time of the first file's attachments, ns (>= 0).
        rotate_bytes: start a new file at the first chunk boundary at or past
            this many bytes (None: no size limit).
        rotate_s: start a new file at the first record stamped this long after
            the file's first message, s of log time (None: no time limit).
        chunk_bytes: close a chunk at this many uncompressed message bytes.
        flush_interval_s: close a chunk open this long, s of wall time.
        read_interval_s: pause between reads of a busy pipe, s of wall time
            (bounds the writer's wake-ups; the pipe must hold this long's records).
        cpus: CPUs the writer runs on (None: inherit the parent's affinity).
    """

    path: str
    metadata: dict[str, str]
    attachments: dict[str, bytes] = field(default_factory=dict)
    state_names: dict[int, str] = field(default_factory=dict)
    t0_ns: int = 0
    rotate_bytes: int | None = None
    rotate_s: float | None = None
    chunk_bytes: int = 256 * 1024
    flush_interval_s: float = 0.5
    read_interval_s: float = 0.02
    cpus: frozenset[int] | None = None


@dataclass(frozen=True)
class WriterSummary:
    """What the writer reports when it has finished its last file.

    Attributes:
        files: every file written, in order.
        messages: messages written, all files.
        invalid_records: records skipped (negative stamp, unknown code).
        control_drops: records the control side reported dropped (end marker), or -1
            when the writer ended without one.
        end_reason: ``"close"``, ``"eof"``, ``"sigterm"`` or ``"error"``.
    """

    files: tuple[str, ...]
    messages: int
    invalid_records: int
    control_drops: int
    end_reason: str


def part_path(path: str | os.PathLike[str], part: int) -> Path:
    """File of rotation part ``part``: ``path`` itself for 0, else ``<stem>_0001<suffix>`` ..."""
    p = Path(path)
    return p if part == 0 else p.with_name(f"{p.stem}_{part:04d}{p.suffix}")


def log_files(path: str | os.PathLike[str]) -> list[Path]:
    """The existing files of the log at ``path``: ``path`` and its rotation parts, in order.

    Parts are collected from ``_0001`` on while they exist (a gap ends the list).
    """
    out = [Path(path)] if Path(path).exists() else []
    part = 1
    while (q := part_path(path, part)).exists():
        out.append(q)
        part += 1
    return out


def stray_parts(path: str | os.PathLike[str]) -> list[Path]:
    """Every existing file that a log at ``path`` would write (``path`` and any ``_NNNN`` part)."""
    p = Path(path)
    pat = re.compile(re.escape(p.stem) + r"_\d{4}" + re.escape(p.suffix) + "$")
    parts = sorted(q for q in p.parent.glob(f"{p.stem}_*{p.suffix}") if pat.match(q.name))
    return ([p] if p.exists() else []) + parts


def software_versions() -> dict[str, str]:
    """Versions written into the metadata: reflexd, python, mcap, zstandard."""
    return {"reflexd": __version__, "python": platform.python_version(),
            "mcap": getattr(mcap, "__version__", "unknown"), "zstandard": zstandard.__version__}


def _media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    return {".json": "application/json", ".toml": "application/toml",
            ".txt": "text/plain"}.get(suffix, "application/octet-stream")


# ---------------------------------------------------------------- MCAP files

class _Sink:
    """The MCAP file being written, its chunks and its rotations.

    Lifecycle: the constructor opens the first file (raises OSError);
    :meth:`add` per message (may close a chunk, may rotate); :meth:`tick` for
    the time-based chunk close; :meth:`close` finishes the last file.
    """

    def __init__(self, cfg: WriterConfig) -> None:
        self.cfg = cfg
        self.files: list[str] = []
        self.messages = 0
        self.invalid = 0
        self.control_drops = -1
        self._seq = [0] * len(TOPICS)
        self._rotate_ns = None if cfg.rotate_s is None else int(cfg.rotate_s * 1_000_000_000)
        self._part = -1
        self._f: IO[bytes] | None = None
        self._w: Writer | None = None
        self._open(cfg.t0_ns)

    def _open(self, t_ns: int) -> None:
        self._part += 1
        path = part_path(self.cfg.path, self._part)
        f = open(path, "wb")  # closed by _finish or abandon
        # The writer closes chunks itself (chunk_bytes / flush_interval_s), so it
        # knows where the chunk boundaries are and can rotate there.
        w = Writer(f, chunk_size=1 << 62, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"reflexd {__version__}")
        # Outside any chunk, right after the header: survives any truncation.
        w.add_metadata(METADATA_NAME, {**self.cfg.metadata, "part": str(self._part)})
        for name, data in self.cfg.attachments.items():
            w.add_attachment(t_ns, t_ns, name, _media_type(name), data)
        self._ids = []
        for topic in TOPICS:
            sid = w.register_schema(CHANNELS[topic][0], SCHEMA_ENCODING, schema_data(topic))
            self._ids.append(w.register_channel(topic, MESSAGE_ENCODING, sid))
        f.flush()
        self._f, self._w = f, w
        self.files.append(str(path))
        self._file_messages = 0
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._chunk_bytes = 0
        self._chunk_opened = 0.0
        self._rotate_due = False

    def add(self, topic: int, stamp_ns: int, data: bytes) -> None:
        """Append one message (log time = publish time = ``stamp_ns``, exact)."""
        if stamp_ns != self._last_ns and (self._rotate_due or (
                self._rotate_ns is not None and self._first_ns is not None
                and stamp_ns - self._first_ns >= self._rotate_ns)):
            self._finish("rotated")
            self._open(stamp_ns)
        assert self._w is not None
        seq = self._seq[topic]
        self._w.add_message(self._ids[topic], stamp_ns, data, stamp_ns, seq)
        self._seq[topic] = (seq + 1) & 0xFFFFFFFF
        self.messages += 1
        self._file_messages += 1
        if self._first_ns is None:
            self._first_ns = stamp_ns
        self._last_ns = stamp_ns
        if self._chunk_bytes == 0:
            self._chunk_opened = time.monotonic()
        self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD
        if self._chunk_bytes >= self.cfg.chunk_bytes:
            self._close_chunk()

    def _close_chunk(self) -> None:
        assert self._w is not None and self._f is not None
        self._w.flush()  # finishes the chunk and flushes the file object to the OS
        self._chunk_bytes = 0
        if self.cfg.rotate_bytes is not None and self._f.tell() >= self.cfg.rotate_bytes:
            self._rotate_due = True

    def seconds_to_flush(self, now_s: float) -> float | None:
        """Wall seconds until the open chunk must be closed (None: no open chunk)."""
        if self._chunk_bytes == 0:
            return None
        return max(0.0, self._chunk_opened + self.cfg.flush_interval_s - now_s)

    def tick(self, now_s: float) -> None:
        """Close the open chunk if it has been open ``flush_interval_s``."""
        left = self.seconds_to_flush(now_s)
        if left is not None and left <= 0.0:
            self._close_chunk()

    def _finish(self, reason: str) -> None:
        w, f = self._w, self._f
        if w is None or f is None:
            return
        self._w = self._f = None
        try:
            w.flush()
            end = {"reason": reason, "messages": str(self._file_messages),
                   "invalid_records": str(self.invalid)}
            if self.control_drops >= 0:
                end["control_drops"] = str(self.control_drops)
            if reason == "rotated":
                end["next_file"] = part_path(self.cfg.path, self._part + 1).name
            w.add_metadata(END_METADATA_NAME, end)
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        finally:
            f.close()

    def close(self, reason: str) -> None:
        """Finish the current file (chunk, end metadata, summary, footer, fsync)."""
        self._finish(reason)

    def abandon(self) -> None:
        """Close the file without finishing it (after an I/O error)."""
        f, self._f, self._w = self._f, None, None
        if f is not None:
            try:
                f.close()
            except OSError:
                pass


# ---------------------------------------------------------------- the process

class _Reader:
    """Reassembles records from pipe reads and feeds them to the encoder and the sink."""

    def __init__(self, encoder: Encoder, sink: _Sink) -> None:
        self.encoder = encoder
        self.sink = sink
        self.buf = bytearray()
        self.ended = False

    def feed(self, data: bytes) -> None:
        """Consume bytes; sets :attr:`ended` at the end marker.

        Raises:
            ProtocolError: the stream does not decode (a bug: the pipe is ours).
            OSError: the file cannot be written.
        """
        buf = self.buf
        buf += data
        off, n = 0, len(buf)
        hs = HEADER.size
        enc, sink = self.encoder, self.sink
        while n - off >= hs:
            kind, length = HEADER.unpack_from(buf, off)
            if n - off - hs < length:
                break
            if kind == K_END:
                if length + hs != END.size:
                    raise ProtocolError("log pipe", f"end marker with length {length}")
                sink.control_drops = END.unpack_from(buf, off)[2]
                self.ended = True
                off += hs + length
                break
            msg = enc.encode(kind, buf, off, length)
            if msg is None:
                sink.invalid += 1
            else:
                sink.add(*msg)
            off += hs + length
        del buf[:off]


def _send(status: Connection, msg: tuple[Any, ...]) -> None:
    try:
        status.send(msg)
    except OSError:  # the control process is gone: nobody to tell
        pass


def run_writer(data: Connection, status: Connection, cfg: WriterConfig) -> None:
    """Entry point of the writer process (a ``multiprocessing`` target; spawn or forkserver).

    ``data`` is the read end of the record pipe (only its file descriptor is
    used); ``status`` receives ``("ready", path)`` once the first file is open
    and the signal handlers are in place, ``("error", errno, strerror,
    filename)`` if it cannot be opened, and ``("done", WriterSummary)`` at the
    end. Blocks until the end marker, EOF, SIGTERM or an error; exits with
    status 0 when the last file was finished cleanly, 1 otherwise.
    """
    code = _run(data.fileno(), status, cfg)
    data.close()
    status.close()
    if code:
        sys.exit(code)


def exec_main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the writer interpreter of ``Logger.start(context="exec")``:
    ``argv[1:]`` are the file descriptors of the record pipe's read end and of
    the status socket, over which the :class:`WriterConfig` arrives first."""
    args = sys.argv if argv is None else argv
    data_fd, status_fd = int(args[1]), int(args[2])
    status = Connection(status_fd)
    try:
        cfg = status.recv()
    except (EOFError, OSError):
        sys.exit(1)  # the logger went away before it sent the configuration
    if not isinstance(cfg, WriterConfig):
        sys.exit(2)
    run_writer(Connection(data_fd, writable=False), status, cfg)


def _run(fd: int, status: Connection, cfg: WriterConfig) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    term = [False]

    def on_term(signum: int, frame: Any) -> None:
        term[0] = True

    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)  # poll() returns at once when a signal arrives
    signal.signal(signal.SIGTERM, on_term)
    if cfg.cpus:
        try:
            os.sched_setaffinity(0, cfg.cpus)
        except OSError as e:
            logger.warning("log writer: cannot run on CPUs %s (%s)", sorted(cfg.cpus), e)
    os.set_blocking(fd, False)
    try:
        sink = _Sink(cfg)
    except OSError as e:
        _send(status, ("error", e.errno or errno.EIO, e.strerror or str(e), e.filename))
        return 1
    _send(status, ("ready", sink.files[0]))
    encoder = Encoder(cfg.state_names)
    reader = _Reader(encoder, sink)
    # Two waits: for data (or a signal) when the pipe is empty, then, after a
    # read, a pause of read_interval_s during which only a signal wakes us. The
    # control thread's writes then mostly find no reader waiting, so they wake
    # nobody: a wake-up per tick measurably slows the tick on a 2-core machine.
    data_poll = select.poll()
    data_poll.register(fd, select.POLLIN)
    data_poll.register(wake_r, select.POLLIN)
    pause = select.poll()
    pause.register(wake_r, select.POLLIN)
    pause_ms = math.ceil(cfg.read_interval_s * 1000)
    reason, code = "eof", 0
    try:
        while True:
            left = sink.seconds_to_flush(time.monotonic())
            data_poll.poll(None if left is None else math.ceil(left * 1000))
            if not term[0]:
                _discard(wake_r)  # a signal other than SIGTERM, if any
                if _read_available(fd, reader):
                    reason = "close" if reader.ended else "eof"
                    break
                sink.tick(time.monotonic())
                pause.poll(pause_ms)
            if term[0]:
                reason = "sigterm"
                _drain(fd, reader)
                break
    except (ProtocolError, OSError) as e:
        logger.error("log writer: %s; finishing %s", e, sink.files[-1])
        reason, code = "error", 1
    except Exception:  # a bug here must still leave a finished file behind
        logger.exception("log writer: unexpected error; finishing %s", sink.files[-1])
        reason, code = "error", 1
    try:
        sink.close(reason)
    except OSError as e:
        logger.error("log writer: cannot finish %s (%s)", sink.files[-1], e)
        sink.abandon()
        code = 1
    _send(status, ("done", WriterSummary(tuple(sink.files), sink.messages, sink.invalid,
                                         sink.control_drops, reason)))
    signal.set_wakeup_fd(-1)
    os.close(wake_r)
    os.close(wake_w)
    return code


def _read_available(fd: int, reader: _Reader) -> bool:
    """Read until the pipe is empty; True at EOF or the end marker."""
    while True:
        try:
            data = os.read(fd, _READ_BYTES)
        except BlockingIOError:
            return False
        if not data:
            return True
        reader.feed(data)
        if reader.ended:
            return True


def _discard(fd: int) -> None:
    try:
        os.read(fd, 512)
    except BlockingIOError:
        pass


def _drain(fd: int, reader: _Reader) -> None:
    """After SIGTERM: take what is in the pipe now (bounded: the writer must end)."""
    for _ in range(64):
        try:
            data = os.read(fd, _READ_BYTES)
        except BlockingIOError:
            return
        if not data:
            return
        reader.feed(data)
        if reader.ended:
            return

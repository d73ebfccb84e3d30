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
control thread's hand-off. Throughput is about 20 000 ticks/s of five messages
on a free core (``benchmarks/logwriter.py``: about 50 us a tick, two thirds of it
the tick's JSON, most of that CPython's float repr): the common tick is decoded
and formatted at once (:meth:`Encoder.encode_tick`) and its messages appended to
the chunk at once (:class:`~reflexd.daemon.runlog.mcapfile.ChunkedWriter`, not
mcap's ``Writer``, whose ``add_message`` alone cost 6 us a message).

Rotation is decided on the records' log time (deterministic in lockstep and
replay): by size when the file has reached ``rotate_bytes`` at a chunk
boundary, by duration when a record's stamp is ``rotate_s`` or more after the
file's first message. A rotation happens only where the stamp changes, so the
records of one tick stay in one file.

Retention (``retain_bytes``): after each rotation the oldest parts are deleted,
``path`` itself first, while all parts together exceed the limit; the live part
never is. Files are created exclusively (``O_EXCL``): the writer never replaces
a file; the control side refuses or removes an earlier log before it starts.

A full disk. Before the first file is created the writer reserves space in a
hidden file next to the log (``.<name>.reserve``, ``posix_fallocate``): the
largest chunk it may write (``chunk_bytes`` plus an eighth, for zstd's worst case
and the message indexes) plus 64 KiB for the end metadata, the summary and the
footer, plus 192 bytes per chunk written (its index in the summary), grown as
chunks are written: about 350 KiB with the default 256 KiB chunks. A write that
fails with ``ENOSPC`` (or ``EDQUOT``) releases the reserve and is retried, so the
file stays consistent with what the MCAP writer recorded; then the writer stops
writing data and finishes the file (end metadata with reason ``"disk_full"``,
summary, footer): a valid, indexed file of what it had. The same happens when
the reserve cannot grow, and when the filesystem's free space falls below
``min_free_bytes`` (checked at every chunk boundary and before the first file).
The writer says so on stderr, sends ``("stopped", why)`` on the status
connection at once and reports ``disk_full`` and ``error`` in its
:class:`WriterSummary`; records that arrive afterwards are read and discarded.
On a filesystem that cannot preallocate (copy-on-write ones such as btrfs or
ZFS) the reserve is best effort.

How a file ends: an end marker from :meth:`Logger.close` (``"close"``); the
pipe's write end closing without one, i.e. the control process died
(``"eof"``); SIGTERM (``"sigterm"``: what is in the pipe is read first); the
disk full or the free-space floor reached (``"disk_full"``, exit status 0: the
file is finished); a protocol error or another I/O error (``"error"``, exit
status 1). SIGINT is ignored: a Ctrl-C in a terminal reaches the whole process
group, and the daemon closes the logger itself.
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import mcap
import zstandard

from reflexd import __version__
from reflexd.daemon.runlog.decode import TICK_TOPICS, TOPICS, Encoder
from reflexd.daemon.runlog.live import LiveServer
from reflexd.daemon.runlog.mcapfile import MESSAGE_HEAD_BYTES, ChunkedWriter
from reflexd.daemon.runlog.records import ATTACHMENT_HEAD, END, HEADER, K_ARM_STATE, K_ATTACHMENT, K_END, TICK
from reflexd.daemon.runlog.scene import SCENE_TOPICS, TASK_ATTACHMENT, SceneBuilder, SceneGeometry
from reflexd.daemon.runlog.schemas import CHANNELS, MESSAGE_ENCODING, SCHEMA_ENCODING, schema_data
from reflexd.drivers.errors import ProtocolError

__all__ = [
    "END_METADATA_NAME", "LOG_FORMAT", "METADATA_NAME", "RESERVED_METADATA_KEYS", "RESERVE_BASE_BYTES",
    "RESERVE_PER_CHUNK_BYTES", "WriterConfig", "WriterSummary", "free_bytes", "log_files", "part_path",
    "reserve_path", "run_writer", "software_versions", "stray_parts",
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
_MESSAGE_OVERHEAD = MESSAGE_HEAD_BYTES  # bytes of an MCAP Message record around its data
#: zstd level of the chunks. Level 1 against mcap's default 3 on the common tick's
#: JSON (benchmarks/logwriter.py): under half the compression time (about 5 against
#: 11 us a tick) and files about 4 % smaller (523 against 542 bytes a tick: the
#: float digits leave level 3's longer search nothing to find).
ZSTD_LEVEL = 1
#: Reserve for the end of a file: end metadata, summary (schemas, channels,
#: statistics, indexes) and footer, bytes, beyond the chunk in flight.
RESERVE_BASE_BYTES = 64 * 1024
#: Reserve per chunk written (its chunk index in the summary), bytes.
RESERVE_PER_CHUNK_BYTES = 192
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
_EVENTS = TOPICS.index("/events")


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
        retain_bytes: delete the oldest parts while all parts exceed this, bytes
            (None: keep all).
        min_free_bytes: stop writing and finish the file when the filesystem has
            less free space than this, bytes (None: no floor; the reserve still
            covers ``ENOSPC``).
        scene: the arm's kinematic constants for the 3D scene's channels
            (:mod:`reflexd.daemon.runlog.scene`), or None: no scene channels.
        live: (host, port) of the live view's WebSocket server
            (:mod:`reflexd.daemon.runlog.live`; port 0: a free one), or None.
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
    retain_bytes: int | None = None
    min_free_bytes: int | None = None
    scene: SceneGeometry | None = None
    live: tuple[str, int] | None = None


@dataclass(frozen=True)
class WriterSummary:
    """What the writer reports when it has finished its last file.

    Attributes:
        files: every file written, in order.
        messages: messages written, all files.
        invalid_records: records skipped (negative stamp, unknown code).
        control_drops: records the control side reported dropped (end marker), or -1
            when the writer ended without one.
        end_reason: ``"close"``, ``"eof"``, ``"sigterm"``, ``"disk_full"`` or ``"error"``.
        disk_full: the writer stopped early for want of space (``ENOSPC``, the
            reserve could not grow, or below ``min_free_bytes``); its last file is
            finished and holds what came before.
        error: why the writer stopped early (disk full, an I/O error), else ``""``.
        discarded: records read after the writer stopped writing (disk full).
        deleted: parts deleted by retention, in order.
    """

    files: tuple[str, ...]
    messages: int
    invalid_records: int
    control_drops: int
    end_reason: str
    disk_full: bool = False
    error: str = ""
    discarded: int = 0
    deleted: tuple[str, ...] = ()


def part_path(path: str | os.PathLike[str], part: int) -> Path:
    """File of rotation part ``part``: ``path`` itself for 0, else ``<stem>_0001<suffix>`` ..."""
    p = Path(path)
    return p if part == 0 else p.with_name(f"{p.stem}_{part:04d}{p.suffix}")


def log_files(path: str | os.PathLike[str]) -> list[Path]:
    """The existing files of the log at ``path``: ``path`` and its rotation parts, in
    part order (retention may have deleted the oldest, ``path`` itself included)."""
    return stray_parts(path)


def stray_parts(path: str | os.PathLike[str]) -> list[Path]:
    """Every existing file that a log at ``path`` would write (``path`` and any
    ``_NNNN`` part), in part order."""
    p = Path(path)
    pat = re.compile(re.escape(p.stem) + r"_(\d{4,})" + re.escape(p.suffix) + "$")
    parts = sorted((int(m.group(1)), q) for q in p.parent.glob(f"{p.stem}_*{p.suffix}")
                   if (m := pat.match(q.name)))
    return ([p] if p.exists() else []) + [q for _, q in parts]


def reserve_path(path: str | os.PathLike[str]) -> Path:
    """The hidden file next to the log that holds the writer's space reserve."""
    p = Path(path)
    return p.with_name(f".{p.name}.reserve")


def free_bytes(folder: str | os.PathLike[str]) -> int:
    """Space an unprivileged process may still write on ``folder``'s filesystem, bytes."""
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def software_versions() -> dict[str, str]:
    """Versions written into the metadata: reflexd, python, mcap, zstandard."""
    return {"reflexd": __version__, "python": platform.python_version(),
            "mcap": getattr(mcap, "__version__", "unknown"), "zstandard": zstandard.__version__}


def _media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    return {".json": "application/json", ".toml": "application/toml",
            ".txt": "text/plain"}.get(suffix, "application/octet-stream")


# ---------------------------------------------------------------- MCAP files

class _Reserve:
    """Space held in a file of its own, released when the disk fills so that the log
    can still be finished (module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.size = 0
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def grow(self, size: int) -> None:
        """Hold at least ``size`` bytes. Raises OSError (``ENOSPC``: not that much left)."""
        if self._fd is not None and size > self.size:
            os.posix_fallocate(self._fd, 0, size)
            self.size = size

    def release(self) -> None:
        """Give the space back (delete the file); safe to call twice."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


class _GuardedFile:
    """The file object the MCAP writer writes to: unbuffered, and on ``ENOSPC`` it
    releases the reserve once and goes on writing where the failed write stopped, so
    that the file always holds exactly what the MCAP writer believes it wrote."""

    def __init__(self, path: Path, reserve: _Reserve) -> None:
        self._f = open(path, "xb", buffering=0)  # never replaces a file (module docstring)
        self._reserve = reserve
        self._pos = 0
        self.disk_full: str | None = None

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        off, n = 0, len(view)
        while off < n:
            try:
                off += self._f.write(view[off:]) or 0
            except OSError as e:
                if e.errno not in _DISK_FULL or not self._reserve.held:
                    raise
                self.disk_full = f"{e.strerror} writing {self._f.name}"
                self._reserve.release()
        self._pos += n
        return n

    def tell(self) -> int:
        return self._pos

    @property
    def name(self) -> str:
        return str(self._f.name)

    def flush(self) -> None:
        pass  # unbuffered: every write is already the kernel's

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()


class _Sink:
    """The MCAP file being written, its chunks and its rotations.

    Lifecycle: the constructor reserves space and opens the first file (raises
    OSError, having created nothing); :meth:`add` per message, or :meth:`add_tick`
    for a tick's messages at once (may close a chunk, may rotate); :meth:`tick` for
    the time-based chunk close; :meth:`close` finishes the last file. After a stop
    for want of space (:attr:`stopped`) the last file is finished and :meth:`add`
    and :meth:`add_tick` discard.
    """

    def __init__(self, cfg: WriterConfig) -> None:
        self.cfg = cfg
        self.files: list[str] = []
        self.deleted: list[str] = []
        self.messages = 0
        self.invalid = 0
        self.discarded = 0
        self.control_drops = -1
        self.stopped: str | None = None  # why the writer stopped early (disk full)
        self._chunks = 0
        # the scene's channels (if any) come after the log's own
        self.topics = TOPICS + (SCENE_TOPICS if cfg.scene is not None else ())
        self.on_open: Callable[[], None] | None = None  # told when a file (part) is opened
        self.live: LiveServer | None = None  # gets every message too (the live view)
        self._seq = [0] * len(self.topics)
        self._rotate_ns = None if cfg.rotate_s is None else int(cfg.rotate_s * 1_000_000_000)
        self._part = -1
        self._f: _GuardedFile | None = None
        self._w: ChunkedWriter | None = None
        self._folder = Path(cfg.path).parent
        below = self._below_floor()
        if below:
            raise OSError(errno.ENOSPC, below, str(self._folder))
        self._reserve = _Reserve(reserve_path(cfg.path))
        try:
            self._reserve.grow(self._reserve_wanted())
            self._open(cfg.t0_ns)
        except BaseException:
            self._reserve.release()
            raise

    def _reserve_wanted(self) -> int:
        return (self.cfg.chunk_bytes + self.cfg.chunk_bytes // 8 + RESERVE_BASE_BYTES
                + RESERVE_PER_CHUNK_BYTES * self._chunks)

    def _below_floor(self) -> str:
        """Why the free space is below ``min_free_bytes`` (``""`` when it is not)."""
        floor = self.cfg.min_free_bytes
        if floor is None:
            return ""
        free = free_bytes(self._folder)
        if free >= floor:
            return ""
        return (f"the free space on {self._folder} is {free / 1e6:.1f} MB, below the log's floor of "
                f"{floor / 1e6:.1f} MB (run.log_min_free_mb)")

    def _open(self, t_ns: int) -> None:
        self._part += 1
        path = part_path(self.cfg.path, self._part)
        f = _GuardedFile(path, self._reserve)  # closed by _finish or abandon
        # The writer closes chunks itself (chunk_bytes / flush_interval_s), so it
        # knows where the chunk boundaries are and can rotate there.
        w = ChunkedWriter(f, level=ZSTD_LEVEL)
        w.start(profile="", library=f"reflexd {__version__}")
        # Outside any chunk, right after the header: survives any truncation.
        w.add_metadata(METADATA_NAME, {**self.cfg.metadata, "part": str(self._part)})
        for name, data in self.cfg.attachments.items():
            w.add_attachment(t_ns, t_ns, name, _media_type(name), data)
        self._ids = []
        for topic in self.topics:
            sid = w.register_schema(CHANNELS[topic][0], SCHEMA_ENCODING, schema_data(topic))
            self._ids.append(w.register_channel(topic, MESSAGE_ENCODING, sid))
        self._f, self._w = f, w
        self.files.append(str(path))
        self._chunks = len(self.cfg.attachments)
        self._retain()
        self._file_messages = 0
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._chunk_bytes = 0
        self._chunk_opened = 0.0
        self._rotate_due = False
        if self.on_open is not None:
            self.on_open()

    def _retain(self) -> None:
        """Delete the oldest parts, never the live one, while all exceed ``retain_bytes``."""
        if self.cfg.retain_bytes is None:
            return
        parts = stray_parts(self.cfg.path)
        live = Path(self.files[-1])
        sizes = {q: q.stat().st_size for q in parts}
        total = sum(sizes.values())
        for q in parts:
            if total <= self.cfg.retain_bytes or q == live:
                return
            q.unlink()
            total -= sizes[q]
            self.deleted.append(str(q))
            logger.info("log writer: deleted %s (the log's parts exceed %d bytes)", q, self.cfg.retain_bytes)

    def add(self, topic: int, stamp_ns: int, data: bytes, *, tick: bool = True) -> None:
        """Append one message (log time = publish time = ``stamp_ns``, exact).

        ``tick=False`` (events): the message neither rotates the file nor counts
        for the rotation's timing, since it may arrive between the records of a tick.
        """
        if self.live is not None:
            self.live.publish(topic, stamp_ns, data)
        if self.stopped is not None:
            self.discarded += 1
            return
        if tick and stamp_ns != self._last_ns and (self._rotate_due or (
                self._rotate_ns is not None and self._first_ns is not None
                and stamp_ns - self._first_ns >= self._rotate_ns)):
            self._finish("rotated")
            if self.stopped is not None:  # the disk filled while the part was finished
                self.discarded += 1
                return
            self._open(stamp_ns)
        assert self._w is not None
        seq = self._seq[topic]
        self._w.add_message(self._ids[topic], stamp_ns, data, stamp_ns, seq)
        self._seq[topic] = (seq + 1) & 0xFFFFFFFF
        self.messages += 1
        self._file_messages += 1
        if tick:
            if self._first_ns is None:
                self._first_ns = stamp_ns
            self._last_ns = stamp_ns
        if self._chunk_bytes == 0:
            self._chunk_opened = time.monotonic()
        self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD
        if self._chunk_bytes >= self.cfg.chunk_bytes:
            self._close_chunk()

    def add_tick(self, stamp_ns: int, topics: Sequence[int], datas: Sequence[bytes]) -> None:
        """Append messages of one stamp (a tick's), in order: what :meth:`add` does for
        each of them with ``tick=True``, with the per-tick checks done once."""
        if self.live is not None:
            self.live.publish_many(stamp_ns, topics, datas)
        if self.stopped is not None:
            self.discarded += len(datas)
            return
        if stamp_ns != self._last_ns:
            if self._rotate_due or (self._rotate_ns is not None and self._first_ns is not None
                                    and stamp_ns - self._first_ns >= self._rotate_ns):
                self._finish("rotated")
                if self.stopped is not None:
                    self.discarded += len(datas)
                    return
                self._open(stamp_ns)
            if self._first_ns is None:
                self._first_ns = stamp_ns
            self._last_ns = stamp_ns
        w, seq, ids, limit = self._w, self._seq, self._ids, self.cfg.chunk_bytes
        assert w is not None
        n = len(datas)
        size = sum(map(len, datas)) + n * _MESSAGE_OVERHEAD
        if self._chunk_bytes + size < limit:  # no chunk closes within: all at once
            if self._chunk_bytes == 0:
                self._chunk_opened = time.monotonic()
            self._chunk_bytes += size
            seqs = [seq[t] for t in topics]
            w.add_messages(stamp_ns, [ids[t] for t in topics], datas, seqs)
            for t, k in zip(topics, seqs, strict=True):
                seq[t] = (k + 1) & 0xFFFFFFFF
            self.messages += n
            self._file_messages += n
            return
        counted = 0  # messages already in self.messages
        for i, (topic, data) in enumerate(zip(topics, datas, strict=True)):
            k = seq[topic]
            w.add_message(ids[topic], stamp_ns, data, stamp_ns, k)
            seq[topic] = (k + 1) & 0xFFFFFFFF
            if self._chunk_bytes == 0:
                self._chunk_opened = time.monotonic()
            self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD
            if self._chunk_bytes >= limit:
                # counted before the close: a stop there writes the count in the end record
                self.messages += i + 1 - counted
                self._file_messages += i + 1 - counted
                counted = i + 1
                self._close_chunk()
                if self.stopped is not None:  # the disk filled: the rest is discarded
                    self.discarded += len(datas) - counted
                    return
        self.messages += n - counted
        self._file_messages += n - counted

    def attach(self, stamp_ns: int, name: str, data: bytes) -> None:
        """An attachment in the current file (after the chunk open now)."""
        if self.stopped is not None:
            self.discarded += 1
            return
        assert self._w is not None
        # written at once, outside the open chunk (which the MCAP writer keeps in memory)
        self._w.add_attachment(stamp_ns, stamp_ns, name, _media_type(name), data)
        self._chunks += 1  # its index in the summary, as a chunk's
        self._after_write()

    def _close_chunk(self) -> None:
        assert self._w is not None and self._f is not None
        self._w.flush()  # finishes the chunk and hands it to the OS
        self._chunk_bytes = 0
        self._chunks += 1
        if self.cfg.rotate_bytes is not None and self._f.tell() >= self.cfg.rotate_bytes:
            self._rotate_due = True
        self._after_write()

    def _after_write(self) -> None:
        """At a chunk boundary: stop if the disk filled or the floor is reached, else
        grow the reserve for the summary's next chunk index."""
        assert self._f is not None
        why = self._f.disk_full or self._below_floor()
        if not why:
            try:
                self._reserve.grow(self._reserve_wanted())
            except OSError as e:
                if e.errno not in _DISK_FULL:
                    raise
                why = f"{e.strerror}: the log's reserve cannot grow on {self._folder}"
        if why:
            self._stop(why)

    def _stop(self, why: str) -> None:
        """Stop writing for want of space: finish the current file with what it has."""
        self.stopped = why
        logger.error("log writer: %s; finishing %s (a valid file of what came before) and "
                     "writing nothing more", why, self.files[-1])
        self._reserve.release()
        self._finish("disk_full")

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
            if self.stopped is not None:
                end["error"] = self.stopped
            w.add_metadata(END_METADATA_NAME, end)
            w.finish()
            os.fsync(f.fileno())
        finally:
            f.close()
        if f.disk_full and self.stopped is None:  # finished on the reserve: nothing more fits
            self.stopped = f.disk_full
            logger.error("log writer: %s; %s is finished, nothing more is written", f.disk_full, f.name)

    def close(self, reason: str) -> None:
        """Finish the current file (chunk, end metadata, summary, footer, fsync) and
        release the reserve."""
        try:
            self._finish(reason)
        finally:
            self._reserve.release()

    def abandon(self) -> None:
        """Close the file without finishing it (after an I/O error)."""
        f, self._f, self._w = self._f, None, None
        self._reserve.release()
        if f is not None:
            try:
                f.close()
            except OSError:
                pass


# ---------------------------------------------------------------- the process

class _Reader:
    """Reassembles records from pipe reads and feeds them to the encoder and the sink."""

    def __init__(self, encoder: Encoder, sink: _Sink,
                 on_stop: Callable[[str], None] | None = None, scene: SceneBuilder | None = None) -> None:
        self.encoder = encoder
        self.sink = sink
        self.buf = bytearray()
        self.ended = False
        self.on_stop = on_stop  # told once, at once, when the sink stops for want of space
        self.scene = scene
        if scene is not None:
            sink.on_open = scene.new_file

    def _scene(self, buf: bytearray, off: int, stamp_ns: int) -> None:
        """The scene's messages due at the arm state at ``buf[off:]`` (its caller checked
        that the scene is on; due is one comparison, the work 50 times a second)."""
        scene = self.scene
        assert scene is not None
        nxt = scene.next_ns
        if nxt is None or stamp_ns >= nxt:
            base, sink = len(TOPICS), self.sink
            for t, stamp, data in scene.arm_record(buf, off):
                sink.add(base + t, stamp, data)

    def feed(self, data: bytes) -> None:
        """Consume bytes; sets :attr:`ended` at the end marker.

        Raises:
            ProtocolError: the stream does not decode (a bug: the pipe is ours).
            OSError: the file cannot be written.
        """
        buf = self.buf
        buf += data
        off, n = 0, len(buf)
        hs, tick_size = HEADER.size, TICK.size
        enc, sink, scene = self.encoder, self.sink, self.scene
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
            if kind == K_ARM_STATE and n - off >= tick_size:
                got = enc.encode_tick(buf, off)
                if got is not None:  # a whole common tick: the fast path
                    sink.add_tick(got[0], TICK_TOPICS, got[1])
                    if scene is not None:
                        self._scene(buf, off, got[0])
                    off += tick_size
                    if sink.stopped is not None and self.on_stop is not None:
                        self.on_stop(sink.stopped)
                        self.on_stop = None
                    continue
            if kind == K_ATTACHMENT:
                self._attachment(buf, off, length)
            else:
                msg = enc.encode(kind, buf, off, length)
                if msg is None:
                    sink.invalid += 1
                else:
                    sink.add(*msg, tick=msg[0] != _EVENTS)
                    if scene is not None:
                        if kind == K_ARM_STATE:
                            self._scene(buf, off, msg[1])
                        elif msg[0] == _EVENTS:
                            for t, stamp, data in scene.event(msg[1], msg[2]):
                                sink.add(len(TOPICS) + t, stamp, data, tick=False)
            off += hs + length
            if sink.stopped is not None and self.on_stop is not None:
                self.on_stop(sink.stopped)
                self.on_stop = None
        del buf[:off]

    def _attachment(self, buf: bytearray, off: int, length: int) -> None:
        hs = ATTACHMENT_HEAD.size
        if HEADER.size + length < hs:
            raise ProtocolError("log pipe", f"attachment record with length {length}")
        _, _, stamp, n_name = ATTACHMENT_HEAD.unpack_from(buf, off)
        end = off + HEADER.size + length
        if off + hs + n_name > end:
            raise ProtocolError("log pipe", f"attachment name of {n_name} bytes in a record of {length}")
        name = bytes(buf[off + hs:off + hs + n_name]).decode("utf-8", "replace")
        if stamp < 0:
            self.sink.invalid += 1
            return
        data = bytes(buf[off + hs + n_name:end])
        if name == TASK_ATTACHMENT and self.scene is not None:  # a task's scene: messages, not a file
            try:
                msgs = self.scene.task(stamp, data)
            except ValueError as e:
                raise ProtocolError("log pipe", str(e)) from None
            for t, s, d in msgs:
                self.sink.add(len(TOPICS) + t, s, d, tick=False)
            return
        self.sink.attach(stamp, name, data)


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
    sink = _open_sink(cfg, status)
    if sink is None:
        return 1
    encoder = Encoder(cfg.state_names)
    scene = None if cfg.scene is None else SceneBuilder(cfg.scene)
    reader = _Reader(encoder, sink, lambda why: _send(status, ("stopped", why)), scene)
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
        error = str(e)
    except Exception as e:  # a bug here must still leave a finished file behind
        logger.exception("log writer: unexpected error; finishing %s", sink.files[-1])
        reason, code = "error", 1
        error = f"{type(e).__name__}: {e}"
    else:
        error = ""
    try:
        sink.close(reason)
    except OSError as e:
        logger.error("log writer: cannot finish %s (%s)", sink.files[-1], e)
        sink.abandon()
        code = 1
        error = error or f"cannot finish {sink.files[-1]}: {e}"
    if sink.stopped is not None:
        reason, error = "disk_full", sink.stopped
    _send(status, ("done", WriterSummary(tuple(sink.files), sink.messages, sink.invalid,
                                         sink.control_drops, reason, disk_full=sink.stopped is not None,
                                         error=error, discarded=sink.discarded,
                                         deleted=tuple(sink.deleted))))
    signal.set_wakeup_fd(-1)
    os.close(wake_r)
    os.close(wake_w)
    if sink.live is not None:
        sink.live.close()
    return code


def _open_sink(cfg: WriterConfig, status: Connection) -> _Sink | None:
    """The live view's server if any (first: a refused address leaves no file behind),
    then the sink with its first file; tells the control side ``ready`` (with the live
    view's address) or ``error`` (then None)."""
    live = None
    try:
        live = _start_live(cfg)
        sink = _Sink(cfg)
    except OSError as e:
        if live is not None:
            live.close()
        _send(status, ("error", e.errno or errno.EIO, e.strerror or str(e), e.filename))
        return None
    sink.live = live
    _send(status, ("ready", sink.files[0], None if live is None else live.address))
    return sink


def _start_live(cfg: WriterConfig) -> LiveServer | None:
    """The live view's server on every channel of the log (None without ``cfg.live``)."""
    if cfg.live is None:
        return None
    topics = TOPICS + (SCENE_TOPICS if cfg.scene is not None else ())
    channels = [(t, CHANNELS[t][0], schema_data(t)) for t in topics]
    latched = [topics.index(t) for t in ("/scene/arm", "/scene/task") if t in topics]
    return LiveServer(cfg.live[0], cfg.live[1], channels, latched)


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

"""The control side of the MCAP run log: pack numbers, hand whole batches to a writer process.

Why a process: threads of one process share the GIL, and a busy encoding
thread was measured to drag a 1 kHz Python loop down to about 160 Hz; closing a
compressed MCAP chunk blocks its caller for milliseconds. So the control thread
only packs each channel's numbers into a fixed binary record (``struct``
``pack_into`` a preallocated buffer, no allocation beyond the call itself),
and once per tick :meth:`Logger.flush_tick` hands the batch to the writer
process (:mod:`reflexd.daemon.runlog.writer`) with one non-blocking ``os.write``
on a pipe. JSON encoding, zstd compression, rotation and file I/O all happen
in that process.

Lifecycle::

    log = Logger.start("run.mcap", config_text, {"skill_sha256": h}, {"skill.json": raw})
    ...                       # every tick:
    log.log_arm_state(...); log.log_command(...); log.log_reference(...)
    log.log_stiffness(...); log.log_timing(...); log.flush_tick()
    ...                       # now and then: if not log.writer_alive(): event + policy
    log.close()               # end marker, writer finishes the file (footer + summary)

Hand-off and drops, and the packing of records: :mod:`reflexd.daemon.runlog.pack`
(the tick path, which Logger inherits); the record layout shared with the
writer: :mod:`reflexd.daemon.runlog.records`. This module starts, watches and
closes the writer process.

Start method: by default (``context="exec"``) the writer is a fresh
interpreter running only :func:`reflexd.daemon.runlog.writer.exec_main`, with
the pipe's read end and one end of a status socket passed as file
descriptors and its configuration sent over that socket. It never imports the
caller's main module, so a plain script, a notebook or a test can start a
logger without an ``if __name__ == "__main__":`` guard (multiprocessing's
``spawn`` and ``forkserver`` contexts, still available, import it again and
need the guard). Never ``fork``: the control process may hold PyBullet, a BLE
event loop thread and locks that a forked child would inherit in an undefined
state. Do not ``fork`` the control process while a logger is open: a forked
child would hold the pipe's write end open, and the writer would not see EOF
when the daemon dies. If the owner never calls :meth:`Logger.close`, the
writer sees EOF when the owner's process ends and still finishes the file.

Liveness: a dead writer shows as ``EPIPE`` on the next flush or as an exit
status in :meth:`Logger.writer_alive`; from then on every record is dropped and
counted. A writer that stopped for want of space (a full disk, the free-space
floor; :mod:`reflexd.daemon.runlog.writer`) says so at once on the status
connection. The daemon polls :meth:`Logger.problem` (not necessarily every
tick: it costs a ``waitpid`` and a ``poll``), which covers both, and raises its
stop policy; records logged after the writer stopped go nowhere.

Where a log may go: :func:`check_log_target` refuses an existing log (or any of
its parts) unless it may be overwritten, and a log that would replace one of
the run's inputs (the skill file, the configuration file) always. The writer
creates every file exclusively, so nothing is replaced behind that check.

Under systemd use ``KillMode=mixed``: with the default ``control-group`` the
writer gets SIGTERM at the same time as the daemon and finishes the file before
the daemon's last ticks (its stop ramp) reach it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import math
import multiprocessing
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from reflexd.daemon.runlog.machine import machine_facts
from reflexd.daemon.runlog.pack import RELIABLE_QUEUE_BYTES, TickPath
from reflexd.daemon.runlog.records import SUPERVISOR_STATE_NAMES
from reflexd.daemon.runlog.scene import SceneGeometry
from reflexd.daemon.runlog.writer import (
    LOG_FORMAT,
    RESERVED_METADATA_KEYS,
    WriterConfig,
    WriterSummary,
    log_files,
    reserve_path,
    run_writer,
    software_versions,
    stray_parts,
)
from reflexd.drivers.errors import ReflexdError

__all__ = ["DEFAULT_BATCH_BYTES", "DEFAULT_QUEUE_BYTES", "LogExists", "LogWriterError", "Logger",
           "check_log_target"]

logger = logging.getLogger(__name__)

#: Default pipe capacity requested, bytes (about 2 s of 1 kHz ticks; Linux's
#: unprivileged ceiling is /proc/sys/fs/pipe-max-size, 1 MiB by default).
DEFAULT_QUEUE_BYTES = 1 << 20
#: Default capacity of the per-tick batch buffer, bytes.
DEFAULT_BATCH_BYTES = 64 * 1024

_KILL_GRACE_S = 2.0


class LogWriterError(ReflexdError):
    """The writer process could not be started (it died or did not answer in time)."""


class LogExists(ReflexdError, ValueError):
    """A log target refused: an existing log without overwrite, or one of the run's inputs."""

    def __init__(self, path: Path, message: str) -> None:
        self.path = path
        super().__init__(message)


def _same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    try:
        return os.path.samefile(a, b)  # hard links and symlinks too
    except OSError:  # one of them does not exist: compare where they would be
        return Path(a).resolve() == Path(b).resolve()


def check_log_target(path: str | os.PathLike[str], *, overwrite: bool,
                     inputs: Sequence[str | os.PathLike[str]] = ()) -> None:
    """Refuse a log at ``path`` that would replace what must stay; no I/O beyond ``stat``.

    Args:
        path: the log's first file (its parts are ``<stem>_NNNN<suffix>``).
        overwrite: an existing log (and its parts) may be replaced.
        inputs: files the run reads (the skill, the configuration): never replaced,
            whatever ``overwrite`` says.

    Raises:
        LogExists: ``path`` or one of its parts is an input, or exists without ``overwrite``
            (the message names the file and ``--overwrite``).
    """
    p = Path(path)
    existing = stray_parts(p)
    for inp in inputs:
        for q in [p, *existing]:
            if _same_file(inp, q):
                raise LogExists(q, f"run.log: {q} is this run's input {inp}; choose another --log "
                                   "(--overwrite never replaces an input)")
    if existing and not overwrite:
        more = f" and {len(existing) - 1} more of its parts" if len(existing) > 1 else ""
        raise LogExists(existing[0], f"run.log: {existing[0]}{more} already exists (the log of an "
                                     "earlier run?); choose another --log, or pass --overwrite "
                                     "(run.log_overwrite = true) to replace it")


def _set_pipe_size(fd: int, want: int) -> int:
    """Ask for a pipe of ``want`` bytes; return the capacity obtained (bytes)."""
    try:
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, want)
    except OSError as e:
        logger.warning("log pipe: cannot raise capacity to %d bytes (%s; see "
                       "/proc/sys/fs/pipe-max-size); using the default", want, e)
    return int(fcntl.fcntl(fd, fcntl.F_GETPIPE_SZ))


def _check_str_map(what: str, d: Mapping[Any, Any]) -> dict[str, str]:
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in d.items()):
        raise ValueError(f"{what} must map strings to strings")
    return dict(d)



class _ExecWriter:
    """The writer interpreter of ``context="exec"`` behind the part of
    multiprocessing's Process interface the logger uses."""

    __slots__ = ("_popen",)

    def __init__(self, popen: subprocess.Popen) -> None:
        self._popen = popen

    @property
    def pid(self) -> int:
        return self._popen.pid

    @property
    def exitcode(self) -> int | None:
        """None while running; the exit status, or -N after signal N (as multiprocessing)."""
        return self._popen.poll()

    def is_alive(self) -> bool:
        return self._popen.poll() is None

    def join(self, timeout: float | None = None) -> None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._popen.wait(timeout)

    def terminate(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self._popen.terminate()

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self._popen.kill()


def _start_exec(rfd: int, cfg: WriterConfig) -> tuple[_ExecWriter, Connection]:
    """Start the writer interpreter on the pipe's read end ``rfd``; returns it
    and the parent's end of the status socket (the configuration already sent)."""
    parent, child = socket.socketpair()
    status = Connection(parent.detach())
    child_fd = child.detach()
    env = dict(os.environ)
    # the child finds reflexd where this process did (as multiprocessing's spawn passes sys.path)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    try:
        popen = subprocess.Popen(
            [sys.executable, "-c", "from reflexd.daemon.runlog.writer import exec_main; exec_main()",
             str(rfd), str(child_fd)],
            pass_fds=(rfd, child_fd), stdin=subprocess.DEVNULL, env=env, close_fds=True)
    except BaseException:
        status.close()
        raise
    finally:
        os.close(child_fd)
    try:
        status.send(cfg)
    except OSError:
        pass  # the writer died at once: start() reports it from the status socket
    return _ExecWriter(popen), status

def _checked_metadata(metadata: Mapping[str, str]) -> dict[str, str]:
    """The caller's metadata plus the software versions and the machine facts
    (:mod:`~reflexd.daemon.runlog.machine`), which it may not set."""
    md = _check_str_map("metadata", metadata)
    versions = {**software_versions(), "numpy": np.__version__, **machine_facts()}
    clash = (RESERVED_METADATA_KEYS | set(versions)) & set(md)
    if clash:
        raise ValueError(f"metadata keys {sorted(clash)} are filled by the logger")
    return {**versions, **md}


def _checked_attachments(attachments: Mapping[str, bytes]) -> dict[str, bytes]:
    atts: dict[str, bytes] = {}
    for name, data in attachments.items():
        if not isinstance(name, str) or not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError("attachments must map names (str) to bytes")
        atts[name] = bytes(data)
    return atts


def _check_sizes(rotate_bytes: int | None, rotate_s: float | None, batch_bytes: int, queue_bytes: int,
                 chunk_bytes: int, flush_interval_s: float, t0_ns: int) -> None:
    if rotate_bytes is not None and (not isinstance(rotate_bytes, int) or rotate_bytes <= 0):
        raise ValueError(f"rotate_bytes must be a positive int or None, got {rotate_bytes!r}")
    if rotate_s is not None and not (math.isfinite(rotate_s) and rotate_s > 0):
        raise ValueError(f"rotate_s must be a positive number of seconds or None, got {rotate_s!r}")
    if batch_bytes < 4096:
        raise ValueError(f"batch_bytes must be >= 4096, got {batch_bytes}")
    if queue_bytes < 4096 or chunk_bytes < 1024:
        raise ValueError("queue_bytes must be >= 4096 and chunk_bytes >= 1024")
    if not (math.isfinite(flush_interval_s) and flush_interval_s > 0):
        raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
    if not isinstance(t0_ns, int) or t0_ns < 0:
        raise ValueError(f"t0_ns must be an int >= 0, got {t0_ns!r}")


def _check_limits(retain_bytes: int | None, min_free_bytes: int | None) -> None:
    for name, v in (("retain_bytes", retain_bytes), ("min_free_bytes", min_free_bytes)):
        if v is not None and (not isinstance(v, int) or v < 0):
            raise ValueError(f"{name} must be an int >= 0 or None, got {v!r}")


def _check_context(context: str, config_text: object) -> None:
    if not isinstance(config_text, str):
        raise ValueError("config_text must be a string")
    if context not in ("exec", "spawn", "forkserver"):
        raise ValueError(f"context must be 'exec', 'spawn' or 'forkserver', got {context!r} "
                         "(fork would copy PyBullet, threads and locks into the writer)")


def _checked_state_names(state_names: Sequence[str] | Mapping[int, str]) -> dict[int, str]:
    names = dict(enumerate(state_names)) if not isinstance(state_names, Mapping) else dict(state_names)
    if not all(isinstance(k, int) and 0 <= k <= 255 and isinstance(v, str) for k, v in names.items()):
        raise ValueError("state_names must map codes 0..255 to strings")
    return names


def _clear_existing(p: Path, overwrite: bool) -> None:
    """Remove an earlier log at ``p`` (and its parts), or refuse without ``overwrite``."""
    existing = stray_parts(p)
    if existing and not overwrite:
        raise FileExistsError(errno.EEXIST, "log exists (pass overwrite=True to replace it)",
                              str(existing[0]))
    for q in existing:
        q.unlink()


def _make_parents(p: Path) -> Path | None:
    """Create ``p``'s missing folders; returns the topmost one created (None: none was)."""
    top, q = None, p.parent
    while not q.exists():
        top, q = q, q.parent
    p.parent.mkdir(parents=True, exist_ok=True)
    return top


def _remove_made(p: Path, top: Path | None) -> None:
    """Remove the folders :func:`_make_parents` created for ``p``, where empty."""
    if top is None:
        return
    q = p.parent
    while True:
        try:
            q.rmdir()
        except OSError:
            return
        if q == top:
            return
        q = q.parent


def _spawn_writer(cfg: WriterConfig, queue_bytes: int, context: str) -> tuple[Any, int, Connection, int]:
    """Start the writer process on a new pipe: (process, the pipe's non-blocking
    write end, the status connection, the pipe's capacity in bytes)."""
    rfd, wfd = os.pipe()
    try:
        got = _set_pipe_size(wfd, queue_bytes)
        os.set_blocking(wfd, False)
        if context == "exec":
            proc, status_r = _start_exec(rfd, cfg)
        else:
            ctx = multiprocessing.get_context(context)
            data_r = Connection(rfd, writable=False)
            rfd = -1  # owned by data_r now
            status_r, status_w = ctx.Pipe(duplex=False)
            try:
                proc = ctx.Process(target=run_writer, args=(data_r, status_w, cfg),
                                   name="reflexd-log-writer", daemon=True)
                proc.start()
            except BaseException:
                status_r.close()
                raise
            finally:
                data_r.close()  # the child has its own copies now
                status_w.close()
    except BaseException:
        os.close(wfd)
        raise
    finally:
        if rfd >= 0:
            os.close(rfd)
    return proc, wfd, status_r, got


def _await_ready(proc: Any, wfd: int, status_r: Connection, p: Path, timeout_s: float) -> str | None:
    """Wait for the writer to report the file open (returns the live view's address, if
    it serves one); on anything else stop it and raise."""
    try:
        msg = status_r.recv() if status_r.poll(timeout_s) else None
    except EOFError:
        msg = ("died",)
    if msg is not None and msg[0] == "ready":
        return msg[2]
    os.close(wfd)
    status_r.close()
    proc.join(_KILL_GRACE_S)
    if proc.is_alive():
        proc.kill()
        proc.join()
    if msg is not None and msg[0] == "error":
        raise OSError(msg[1], msg[2], msg[3])
    if msg is None:
        raise LogWriterError(f"log writer did not open {p} within {timeout_s} s")
    raise LogWriterError(f"log writer died while starting (exit code {proc.exitcode}; "
                         "its traceback is on stderr; a main module that starts a "
                         "Logger must guard it with if __name__ == '__main__')")


class Logger(TickPath):
    """The control side of one run log. Create with :meth:`start`; not thread-safe
    (one control thread packs and flushes).

    The tick path, the ``log_*`` methods and :meth:`flush_tick`, is inherited
    from :class:`~reflexd.daemon.runlog.pack.TickPath` (documented there).
    """

    __slots__ = ("_proc", "_fd", "_status", "_path", "_queue_bytes", "_buf", "_view", "_cap",
                 "_n", "_nrec", "_rem", "_rem_view", "_rem_off", "_rem_len", "_drops",
                 "_bytes_sent", "_records_sent", "_partial_writes", "_emg_lost", "_dead",
                 "_summary", "_block", "_rem_own", "_reliable", "_reliable_bytes", "_reliable_cap",
                 "_stamp", "_problem", "_made", "_live")

    def __init__(self, proc: Any, fd: int, status: Connection, path: Path, queue_bytes: int,
                 batch_bytes: int, block_when_full: bool, made: Path | None = None,
                 live: str | None = None) -> None:
        """Internal: use :meth:`start`."""
        self._proc = proc
        self._fd = fd
        self._status = status
        self._path = path
        self._queue_bytes = queue_bytes
        self._buf = bytearray(batch_bytes)
        self._view = memoryview(self._buf)
        self._cap = batch_bytes
        self._n = 0  # bytes packed in the current batch
        self._nrec = 0  # records in the current batch
        self._rem = bytearray(batch_bytes)  # unwritten tail of a partly written batch
        self._rem_own = self._rem_view = memoryview(self._rem)
        self._rem_off = self._rem_len = 0
        self._reliable: deque[bytes | bytearray] = deque()  # events and attachments not yet written
        self._reliable_bytes = 0
        self._reliable_cap = RELIABLE_QUEUE_BYTES
        self._stamp = 0  # the latest tick's stamp (log_timing), for attach
        self._problem: str | None = None
        self._made = made  # the topmost folder start() created
        self._live = live  # the live view's HOST:PORT
        logger.info("logging to %s (writer pid %d, pipe %d bytes)", path, proc.pid, queue_bytes)
        self._drops = self._bytes_sent = self._records_sent = self._partial_writes = self._emg_lost = 0
        self._block = block_when_full
        self._dead = False
        self._summary: WriterSummary | None = None

    # ------------------------------------------------------------ lifecycle

    @classmethod
    def start(cls, path: str | os.PathLike[str], config_text: str, metadata: Mapping[str, str],
              attachments: Mapping[str, bytes], *, rotate_bytes: int | None = None,
              rotate_s: float | None = None, queue_bytes: int = DEFAULT_QUEUE_BYTES,
              batch_bytes: int = DEFAULT_BATCH_BYTES, chunk_bytes: int = 256 * 1024,
              flush_interval_s: float = 0.5, t0_ns: int = 0, scene: SceneGeometry | None = None,
              live: tuple[str, int] | None = None,
              state_names: Sequence[str] | Mapping[int, str] = SUPERVISOR_STATE_NAMES,
              overwrite: bool = False, block_when_full: bool = False, start_timeout_s: float = 10.0,
              context: str = "exec", writer_cpus: set[int] | None = None, retain_bytes: int | None = None,
              min_free_bytes: int | None = None, make_parents: bool = False) -> Logger:
        """Start the writer process on ``path`` and return the logger.

        Args:
            path: first file of the log (``*.mcap``); rotation parts get
                ``_0001``, ``_0002`` ... before the suffix.
            config_text: the daemon's configuration (TOML text), metadata key ``config``.
            metadata: further metadata keys (versions of what the caller knows,
                ``skill_sha256`` ...); may not use the keys the logger fills
                (``format``, ``kind``, ``part``, ``config`` and the software versions).
            attachments: name -> bytes (the skill file), in every file.
            rotate_bytes: new file at the first chunk boundary at or past this
                size, bytes (None: no limit).
            rotate_s: new file when a record is stamped this long after the
                file's first message, s of log time (None: no limit).
            queue_bytes: pipe capacity to ask for, bytes (see :attr:`queue_bytes`).
            batch_bytes: capacity of one tick's batch, bytes.
            chunk_bytes: uncompressed bytes per MCAP chunk (the most a kill -9 loses).
            flush_interval_s: a chunk open this long (wall time) is closed, s.
            t0_ns: time stamped on the first file's attachments, ns.
            state_names: supervisor state names, by code (a sequence: code = index).
            overwrite: replace an existing log at ``path`` (and its parts).
            block_when_full: for a ``lockstep`` clock only: :meth:`flush_tick`
                waits for room instead of dropping, so a loop faster than the
                writer loses nothing (it slows to the writer's pace). Never with
                a ``realtime`` clock: it makes the tick path block.
            start_timeout_s: how long to wait for the writer to open the file, s.
            context: ``"exec"`` (default: a fresh interpreter that imports only the
                writer), ``"spawn"`` or ``"forkserver"`` (multiprocessing's; they
                import the main module again), never ``"fork"`` (module doc).
            writer_cpus: CPUs to run the writer on (None: inherit this process's affinity).
            retain_bytes: after a rotation, delete the oldest parts (never the live
                one) while all parts exceed this, bytes (None: keep every part).
            min_free_bytes: stop writing and finish the file below this much free space,
                bytes (None: no floor; a full disk is still handled by the writer's reserve).
            make_parents: create ``path``'s missing folders (removed by :meth:`discard` or a failed start).
            scene: the arm's kinematics: the 3D scene's channels (module ``scene``).
            live: (host, port) to serve the live view on (module ``live``; port 0: any).

        Blocks until the writer has opened the first file (typically a few
        hundred ms for the spawn). When it cannot, nothing is left behind.

        Raises:
            ValueError: a bad argument (named).
            FileExistsError: a log exists at ``path`` and ``overwrite`` is False.
            OSError: the writer cannot create the file (as the writer saw it), or there
                is not room for its reserve or above ``min_free_bytes`` (``ENOSPC``).
            LogWriterError: the writer died or did not answer within ``start_timeout_s``.
        """
        _check_context(context, config_text)
        md = _checked_metadata(metadata)
        atts = _checked_attachments(attachments)
        _check_sizes(rotate_bytes, rotate_s, batch_bytes, queue_bytes, chunk_bytes, flush_interval_s, t0_ns)
        names = _checked_state_names(state_names)
        _check_limits(retain_bytes, min_free_bytes)
        p = Path(path)
        _clear_existing(p, overwrite)
        cfg = WriterConfig(
            path=str(p), metadata={"format": str(LOG_FORMAT), "kind": "run", "config": config_text, **md},
            attachments=atts, state_names=names, t0_ns=t0_ns, rotate_bytes=rotate_bytes,
            rotate_s=rotate_s, chunk_bytes=chunk_bytes, flush_interval_s=flush_interval_s,
            cpus=None if writer_cpus is None else frozenset(writer_cpus),
            retain_bytes=retain_bytes, min_free_bytes=min_free_bytes, scene=scene, live=live)
        made = _make_parents(p) if make_parents else None
        try:
            proc, wfd, status_r, got = _spawn_writer(cfg, queue_bytes, context)
            address = _await_ready(proc, wfd, status_r, p, start_timeout_s)
        except BaseException:
            _remove_made(p, made)
            raise
        return cls(proc, wfd, status_r, p, got, batch_bytes, block_when_full, made, address)

    def close(self, timeout_s: float = 5.0) -> WriterSummary | None:
        """Hand off what is left plus the end marker, and wait for the writer to finish.

        Blocks up to about ``timeout_s`` (waiting for pipe room and for the
        writer), plus a 2 s grace when the writer must be stopped: a writer
        still running at the deadline gets SIGTERM (it finishes its file), then
        SIGKILL. Safe to call twice (returns the first result).

        Returns:
            The writer's summary (files, counts, why it ended), or None when the
            writer was already dead or never answered.
        """
        if self._fd < 0:
            return self._summary
        deadline = time.monotonic() + timeout_s
        n_reliable = len(self._reliable)
        if not self._dead:
            drops = self._drops
            tail = (bytes(self._rem_view[self._rem_off:self._rem_len]) + b"".join(self._reliable)
                    + bytes(self._view[:self._n]) + self._end_record(drops))
            if self._write_all(tail, deadline):
                self._records_sent += self._nrec + n_reliable
                self._bytes_sent += len(tail)
            else:
                self._drops += self._nrec + n_reliable
        else:
            self._drops += self._nrec + n_reliable
        self._reliable.clear()
        self._reliable_bytes = 0
        self._n = self._nrec = self._rem_len = self._rem_off = 0
        os.close(self._fd)  # EOF for the writer, in case the end marker did not make it
        self._fd = -1
        self._read_summary(deadline)
        self._proc.join(max(0.0, deadline - time.monotonic()))
        if self._proc.is_alive():
            logger.warning("log writer (pid %d) still busy after %.1f s: terminating it",
                           self._proc.pid, timeout_s)
            self._proc.terminate()  # it finishes its file on SIGTERM ...
            try:
                os.kill(self._proc.pid, signal.SIGCONT)  # ... even if someone stopped it
            except ProcessLookupError:
                pass
            self._proc.join(_KILL_GRACE_S)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
            self._read_summary(time.monotonic())  # a SIGTERMed writer reports too
        self._status.close()
        s = self._summary
        if s is not None:
            logger.info("log closed: %d messages in %d file(s), %d records dropped",
                        s.messages, len(s.files), self._drops)
            if s.error:
                logger.error("the log stopped before the run's end: %s (%s is finished; "
                             "%d records after it were not written)", s.error, s.files[-1], s.discarded)
        return s

    def discard(self) -> None:
        """Close, then delete every file of this log and the folders :meth:`start`
        created: for a run that ends before its first tick, whose log would hold
        nothing (its files were created by this logger's writer, never an earlier log's)."""
        self.close()
        for q in log_files(self._path):
            q.unlink(missing_ok=True)
        reserve_path(self._path).unlink(missing_ok=True)
        _remove_made(self._path, self._made)

    def _take_status(self, msg: tuple[Any, ...]) -> None:
        if msg[0] == "stopped" and self._problem is None:
            self._problem = str(msg[1])
        elif msg[0] == "done":
            self._summary = msg[1]

    def _read_summary(self, deadline: float) -> None:
        """Take the writer's messages until its ``("done", summary)``, or until ``deadline``."""
        try:
            while self._summary is None and self._status.poll(max(0.0, deadline - time.monotonic())):
                self._take_status(self._status.recv())
        except (EOFError, OSError):
            pass

    def _write_all(self, data: bytes | memoryview, deadline: float | None) -> bool:
        """Write ``data`` whole, waiting for room until ``deadline`` (monotonic s; None:
        for as long as the writer lives). Used by :meth:`close` and in
        ``block_when_full`` mode only; False if the deadline passed or the writer died."""
        view = memoryview(data)
        off = 0
        poller = None  # made when the pipe is first full: a write that finds room needs none
        while off < len(view):
            try:
                off += os.write(self._fd, view[off:])
                continue
            except BlockingIOError:
                pass
            except BrokenPipeError:
                self._mark_dead("broken pipe")
                return False
            if poller is None:
                poller = select.poll()
                poller.register(self._fd, select.POLLOUT)
            if deadline is None:
                if not self.writer_alive():
                    return False
                poller.poll(100)
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                logger.warning("log pipe still full at close: %d bytes not handed off",
                               len(view) - off)
                return False
            poller.poll(math.ceil(left * 1000))
        return True

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------ state

    @property
    def path(self) -> Path:
        """The log's first file."""
        return self._path

    @property
    def live_address(self) -> str | None:
        """``HOST:PORT`` the writer serves the live view on (None: no live view)."""
        return self._live

    @property
    def drops(self) -> int:
        """Records dropped so far (full pipe, full batch buffer, dead writer)."""
        return self._drops

    @property
    def bytes_sent(self) -> int:
        """Bytes handed to the pipe so far."""
        return self._bytes_sent

    @property
    def records_sent(self) -> int:
        """Records handed to the pipe so far (a partly written batch counts as sent)."""
        return self._records_sent

    @property
    def partial_writes(self) -> int:
        """Batches the pipe took only in part (their tail was sent on a later flush)."""
        return self._partial_writes

    @property
    def queue_bytes(self) -> int:
        """Capacity of the pipe obtained from the kernel, bytes."""
        return self._queue_bytes

    @property
    def writer_pid(self) -> int | None:
        """Process id of the writer."""
        return self._proc.pid

    @property
    def writer_exitcode(self) -> int | None:
        """The writer's exit status once it has exited (negative: killed by that signal)."""
        return self._proc.exitcode

    @property
    def summary(self) -> WriterSummary | None:
        """The writer's summary once :meth:`close` has returned it."""
        return self._summary

    def files(self) -> list[Path]:
        """The log's files that exist now, in order."""
        return log_files(self._path)

    def problem(self) -> str | None:
        """Why the log stopped before the run's end, or None while it is written (and after
        a clean :meth:`close`): the disk full or the free-space floor reached (the
        writer's words), the writer gone, or (after close) no summary from it.
        Non-blocking: a ``waitpid`` and a ``poll`` of the status connection."""
        if self._problem is not None:
            return self._problem
        if self._fd < 0:
            s = self._summary
            if s is None:
                self._problem = "the log writer did not report how it ended (its last file may be unfinished)"
            elif s.error:
                self._problem = s.error
            return self._problem
        try:
            while self._summary is None and self._status.poll(0):
                self._take_status(self._status.recv())
        except (EOFError, OSError):
            pass
        if self._problem is None and not self.writer_alive():
            self._problem = f"the log writer is gone (exit code {self._proc.exitcode})"
        return self._problem

    def attach(self, name: str, data: bytes | bytearray | memoryview, stamp_ns: int | None = None) -> bool:
        """Attach a file to the log now: an MCAP attachment in the current part (log
        and create time ``stamp_ns``, default the latest tick's stamp).

        It takes the reliable path of events (never dropped for a full pipe: queued
        and retried at every flush, handed off at the latest by :meth:`close`). Call
        it on the control thread, like the tick path. Returns False when it was
        dropped and counted: the writer is gone, or the queue of waiting events and
        attachments holds ``RELIABLE_QUEUE_BYTES`` already.

        Raises:
            ValueError: ``name`` is not a string or longer than 65535 bytes (UTF-8), or
                ``data`` not bytes.
            RuntimeError: the logger is closed.
        """
        if self._fd < 0:
            raise RuntimeError("attach() on a closed Logger")
        if not isinstance(name, str) or not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError("attach(name, data): a str and bytes")
        enc = name.encode("utf-8")
        if len(enc) > 0xFFFF:
            raise ValueError(f"attachment name of {len(enc)} bytes (at most 65535)")
        return self._queue_attachment(self._stamp if stamp_ns is None else stamp_ns, enc, bytes(data))

    def writer_alive(self) -> bool:
        """False once the writer has exited or its pipe has closed (``EPIPE``).

        Non-blocking (one ``waitpid(WNOHANG)``); logs an error the first time it
        finds the writer dead.
        """
        if self._dead:
            return False
        code = self._proc.exitcode
        if code is not None:
            self._mark_dead(f"exit code {code}")
            return False
        return True

    def _mark_dead(self, why: str) -> None:
        if not self._dead:
            self._dead = True
            logger.error("log writer (pid %s) is gone (%s): %s is no longer written; "
                         "records are dropped from now on", self._proc.pid, why, self._path)

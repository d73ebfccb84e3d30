"""Planning off the control loop: ``load`` and ``task`` requests run on a worker thread.

Reading a skill file, checking it and generalising a task take from
milliseconds to seconds, and a bad request (a FIFO, a file nested 100000 deep)
could block or crash whatever thread runs it. So neither the control loop nor
the socket's server thread does: the runner hands the job to a
:class:`Planner`, whose worker thread runs it with a time limit, and the loop
takes a finished job from the planner's ready slot between ticks (one
attribute read per tick; no lock is held while a job runs).

Contract of a job (:meth:`Planner.submit`):

* At most one job at a time: one being planned, or planned and not yet taken
  by the loop, or one past its time limit still running. Another is refused
  (:class:`~reflexd.daemon.control.protocol.CommandRefused`).
* A job that raises (any :class:`Exception`: a bad file, a task out of the
  workspace, RecursionError, MemoryError) settles its Deferred with
  ``refused`` and the reason; nothing changes.
* A job that ends after its time limit is discarded; its client has been told
  ``planning took longer than N s`` by the server (the Deferred's timeout).
* A job that ends in time waits in the ready slot for the loop, which settles
  its Deferred when it applies the result, and discards the result if the
  Deferred was settled meanwhile (the timeout won).

:func:`read_skill_file` is the load's reading: regular files only, opened
without blocking (a FIFO must not hang the worker), at most
:data:`MAX_SKILL_BYTES`.
"""

from __future__ import annotations

import logging
import os
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from reflexd.daemon.control.protocol import PLAN_TIME_LIMIT_S, CommandRefused, Peer
from reflexd.daemon.control.server import Deferred
from reflexd.daemon.loop import gil_ceiling

__all__ = ["MAX_SKILL_BYTES", "Job", "Planner", "read_skill_file"]

log = logging.getLogger(__name__)

#: The largest skill file ``load`` reads, bytes (16 MiB; a learned skill is about 1 MB).
MAX_SKILL_BYTES = 16 * 1024 * 1024


def read_skill_file(path: str | os.PathLike[str], max_bytes: int = MAX_SKILL_BYTES) -> bytes:
    """The bytes of the skill file at ``path``.

    Opened with ``O_NONBLOCK`` and checked with ``fstat`` before anything is read,
    so a FIFO, a device or a socket is refused without blocking. Symlinks are
    followed (to a regular file).

    Raises:
        ValueError: no such file, not a regular file, larger than ``max_bytes``,
            or unreadable; the message names the path.
    """
    p = os.fspath(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY)
    except FileNotFoundError:
        raise ValueError(f"{p}: no such file") from None
    except OSError as e:
        raise ValueError(f"{p}: cannot open: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{p}: not a regular file (a skill is loaded from a regular file, "
                             "not a FIFO, device, socket or directory)")
        if st.st_size > max_bytes:
            raise ValueError(f"{p}: {st.st_size} bytes, larger than the {max_bytes} bytes a skill "
                             "file may have")
        chunks, total = [], 0
        while chunk := os.read(fd, 1 << 20):
            total += len(chunk)
            if total > max_bytes:  # it grew since the fstat
                raise ValueError(f"{p}: larger than the {max_bytes} bytes a skill file may have")
            chunks.append(chunk)
        return b"".join(chunks)
    except OSError as e:
        raise ValueError(f"{p}: cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)


@dataclass(eq=False)
class Job:
    """One planning job.

    Attributes:
        kind: the request, ``"load"`` or ``"task"``.
        peer: who asked.
        deferred: its reply, settled by the planner (an error) or by the loop (applied).
        deadline_s: monotonic time after which the result is discarded.
        result: what the work returned (set before the job is ready).
    """

    kind: str
    peer: Peer
    deferred: Deferred
    deadline_s: float
    result: Any = None


class Planner:
    """The worker that plans ``load`` and ``task`` jobs (module docstring).

    Args:
        time_limit_s: each job's limit, s (default
            :data:`~reflexd.daemon.control.protocol.PLAN_TIME_LIMIT_S`).

    Threads: :meth:`submit` from any thread (the socket's server thread); the
    work on a daemon thread of its own, one per job (a job stuck past its limit
    never holds up the process's exit); :attr:`ready` and :meth:`take` on the
    loop thread.
    """

    def __init__(self, time_limit_s: float | None = None) -> None:
        self.time_limit_s = float(PLAN_TIME_LIMIT_S if time_limit_s is None else time_limit_s)
        if not self.time_limit_s > 0:
            raise ValueError("Planner: time_limit_s must be > 0")
        self._lock = threading.Lock()
        self._job: Job | None = None  # submitted and not yet taken or discarded
        # the job whose work() has not returned (it may have overrun its limit);
        # cleared before the client can hear of the result, so a client that
        # sends its next request on the answer never finds the worker busy
        self._running: Job | None = None
        #: the finished job waiting for the loop, or None; read without the lock
        self.ready: Job | None = None

    def deferred(self, kind: str) -> Deferred:
        """The Deferred of a new job: its timeout is the planning time limit."""
        return Deferred(self.time_limit_s, f"{kind}: planning took longer than {self.time_limit_s:g} s; "
                                           "nothing changed (the late result is discarded)")

    def submit(self, kind: str, work: Callable[[], Any], peer: Peer, deferred: Deferred) -> None:
        """Run ``work()`` on the worker; its result becomes :attr:`ready`.

        Raises:
            CommandRefused: another job is being planned, waits for the loop, or
                overran its limit and is still running.
        """
        with self._lock:
            if self._job is not None or self._running is not None:
                raise CommandRefused("another load or task is being planned; try again when it is "
                                     "answered")
            job = Job(kind, peer, deferred, time.monotonic() + self.time_limit_s)
            self._job = self._running = job
            threading.Thread(target=self._work, args=(job, work), daemon=True,
                             name=f"reflexd-planner-{kind}").start()

    def take(self) -> Job | None:
        """The ready job, removed (the loop applies it and settles its Deferred); None if none."""
        with self._lock:
            job, self.ready = self.ready, None
            if job is not None:
                self._job = None
            return job

    def _work(self, job: Job, work: Callable[[], Any]) -> None:
        gil_ceiling.join()  # it shares the loop's interpreter lock
        try:
            result = work()
        except Exception as e:  # RecursionError and MemoryError too: refused, the daemon goes on
            if not isinstance(e, ValueError):
                log.error("planning a %s failed", job.kind, exc_info=True)
            reason = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
            self._finish(job, None)  # free before the answer: the client may submit on it
            job.deferred.refuse(reason)
            return
        if job.deferred.settled or time.monotonic() > job.deadline_s:
            log.warning("a %s finished after its %g s limit; its result is discarded", job.kind,
                        self.time_limit_s)
            self._finish(job, None)
            return
        job.result = result
        self._finish(job, job)

    def _finish(self, job: Job, ready: Job | None) -> None:
        with self._lock:
            if self._running is job:
                self._running = None
            if ready is not None:
                self.ready = ready
            elif self._job is job:
                self._job = None
